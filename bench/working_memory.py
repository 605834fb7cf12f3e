"""A policy step with glibc's malloc as it is and with freed memory kept
(``selfcam_jax.working_memory``), timed in alternating blocks, so both see
the same load.

    .venv/bin/python -m bench.working_memory                         # saliency + ResNet-101, ResNet-101
    .venv/bin/python -m bench.working_memory --models resnet50 --rounds 20

Each row is the JAX step of ``selfcam bench inference`` (BatchNorm folded,
convolutions as matrix products on a CPU). Malloc's rules hold for a whole
process, so each side runs in a process of its own, one with glibc left as it
is and one that keeps freed memory; the parent tells them in turn to run a
block of calls, and only one runs at a time. Prints per row the median
milliseconds and page faults per call of each side, the ratio (below 1:
keeping freed memory is faster), and the machine.
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import sys
import time
from multiprocessing.connection import Connection

import numpy as np

from selfcam_jax import machine
from selfcam_jax.bench_inference import MODELS, BenchSettings, policy_step
from selfcam_jax.working_memory import keep_freed_memory

WARMUP_CALLS = 3


def _run_blocks(connection: Connection, model: str, settings: BenchSettings, keep: bool) -> None:
    """A side's process: build the step, then on every request run that many
    calls and send back their (seconds, page faults)."""
    if keep and not keep_freed_memory():
        connection.send(RuntimeError("this process's C library is not glibc; nothing to compare"))
        return
    step = policy_step(MODELS[model], settings)
    for _ in range(WARMUP_CALLS):
        step()
    connection.send("ready")
    while (calls := connection.recv()) > 0:
        block = []
        for _ in range(calls):
            faults, start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
            step()
            block.append((time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults))
        connection.send(block)


def compare(model: str, settings: BenchSettings, rounds: int, calls: int) -> dict[str, float | str]:
    context = multiprocessing.get_context("spawn")  # a fresh process: no malloc state carried over
    sides = []
    for keep in (False, True):
        parent, child = context.Pipe()
        process = context.Process(target=_run_blocks, args=(child, model, settings, keep), daemon=True)
        process.start()
        sides.append((parent, process))
    for parent, _ in sides:
        if isinstance(answer := parent.recv(), Exception):
            raise answer
    results: list[list[tuple[float, int]]] = [[], []]
    for _ in range(rounds):
        for (parent, _), into in zip(sides, results):
            parent.send(calls)
            into.extend(parent.recv())
    for parent, process in sides:
        parent.send(0)
        process.join()
    (released_s, released_faults), (kept_s, kept_faults) = (np.median(np.array(r), axis=0) for r in results)
    return {
        "model": model,
        "released_ms": float(released_s * 1e3),
        "kept_ms": float(kept_s * 1e3),
        "ratio": float(kept_s / released_s),
        "released_faults": float(released_faults),
        "kept_faults": float(kept_faults),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", choices=tuple(MODELS), default=["saliency+resnet101", "resnet101"])
    parser.add_argument("--rounds", type=int, default=10, help="alternating blocks per side (default 10)")
    parser.add_argument("--calls", type=int, default=3, help="calls per block (default 3)")
    parser.add_argument("--size", type=int, default=224, help="frame height and width (default 224)")
    parser.add_argument("--width", type=float, default=1.0, help="width multiplier of the nets (default 1)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.calls < 1 or args.size < 32 or args.width <= 0:
        print(
            "bench.working_memory: --rounds and --calls must be at least 1, --size at least 32, --width above 0",
            file=sys.stderr,
        )
        return 2
    settings = BenchSettings(size=args.size, width=args.width)
    print(f"{'model':<20} {'as is ms':>9} {'kept ms':>8} {'ratio':>6} {'faults/call as is':>18} {'kept':>6}")
    try:
        for name in args.models:
            row = compare(name, settings, args.rounds, args.calls)
            print(
                f"{row['model']:<20} {row['released_ms']:>9.1f} {row['kept_ms']:>8.1f} {row['ratio']:>6.3f}"
                f" {row['released_faults']:>18.0f} {row['kept_faults']:>6.0f}"
            )
    except RuntimeError as error:
        print(f"bench.working_memory: {error}", file=sys.stderr)
        return 2
    print(f"({args.rounds} alternating blocks of {args.calls} calls per side, each side its own process; medians)")
    print(f"machine: {machine.summary(machine.describe())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
