"""Benchmarks and their aids, run from the repository root (``python -m bench.offsets``,
``python bench/closed_loop.py``); not part of the installed package."""
