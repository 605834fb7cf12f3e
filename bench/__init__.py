"""Benchmarks and harnesses that measure selfcam but are not shipped with it:
run from the repository root as ``python -m bench.NAME`` (each module's
docstring shows its command line). ``selfcam bench inference`` is the one
benchmark in the installed package, for users to run on their own machine.
"""
