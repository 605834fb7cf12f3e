"""Time to label one 1920×1080 pair on one core (the project's target: < 1 s;
the thesis allowed itself 20 s), against references measured in the same run:
SIFT detection alone on both images, and the thesis's method (SIFT at full
resolution, ratio test, plain mean of the displacements).

    .venv/bin/python -m bench.offsets            # median of 7 runs each
    .venv/bin/python -m bench.offsets --runs 15 --json out.json

Both wall-clock and CPU time are reported: OpenCV runs on one thread here, so
CPU time is the time on one core even when other work shares the machine,
and the target is judged on it; wall-clock equals it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable

import cv2
import numpy as np

from bench import rotation_pairs as rp
from rig.offsets import OffsetSettings, estimate_offset

TARGET_S = 1.0
FULL_RESOLUTION = OffsetSettings(max_side=10_000)  # no reduction: what the thesis ran


def test_pair(seed: int) -> rp.Pair:
    """A cluttered 1920×1080 pair, pan and tilt within the rig's ±8°/±5°."""
    return rp.make_pair(rp.SETUPS["rig 1920×1080"], "cluttered", np.random.default_rng(seed), rp.PhotoLibrary())


def sift_both(pair: rp.Pair) -> None:
    for image in (pair.centred, pair.offset):
        cv2.SIFT_create().detectAndCompute(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None)


def contenders(pair: rp.Pair) -> dict[str, Callable[[], object]]:
    return {
        "SIFT detection only, both images, full size": lambda: sift_both(pair),
        "thesis: full-size SIFT + ratio test + mean": lambda: estimate_offset(
            pair.centred, pair.offset, method="mean", settings=FULL_RESOLUTION
        ),
        "selfcam: homography (default settings)": lambda: estimate_offset(pair.centred, pair.offset),
        "selfcam: homography at full size": lambda: estimate_offset(
            pair.centred, pair.offset, settings=FULL_RESOLUTION
        ),
    }


def time_interleaved(functions: dict[str, Callable[[], object]], runs: int) -> dict[str, dict[str, list[float]]]:
    """Wall and CPU seconds of ``runs`` calls of each function, taking turns so
    that load on a shared machine falls on all of them alike."""
    times = {name: {"wall": [], "cpu": []} for name in functions}
    for function in functions.values():
        function()  # warm-up: first calls pay for allocations and page faults
    for _ in range(runs):
        for name, function in functions.items():
            wall, cpu = time.perf_counter(), time.process_time()
            function()
            times[name]["cpu"].append(time.process_time() - cpu)
            times[name]["wall"].append(time.perf_counter() - wall)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the numbers to this file")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    times = time_interleaved(contenders(test_pair(args.seed)), args.runs)
    medians = {
        name: {clock: statistics.median(values) for clock, values in clocks.items()} for name, clocks in times.items()
    }
    reference = medians["thesis: full-size SIFT + ratio test + mean"]
    print(f"1920×1080 pair, cv2.setNumThreads(1), median of {args.runs} runs (OpenCV {cv2.__version__})")
    print(f"{'':46s} {'CPU s':>7s} {'vs thesis':>9s} {'wall s':>7s} {'vs thesis':>9s}")
    for name, median in medians.items():
        print(
            f"{name:46s} {median['cpu']:7.3f} {median['cpu'] / reference['cpu']:8.2f}× "
            f"{median['wall']:7.3f} {median['wall'] / reference['wall']:8.2f}×"
        )
    ours = medians["selfcam: homography (default settings)"]["cpu"]
    print(
        f"target < {TARGET_S:g} s on one core for selfcam's default: {'met' if ours < TARGET_S else 'NOT met'} "
        f"({ours:.3f} CPU s; the thesis's budget was 20 s)"
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(
                {"runs": args.runs, "median_s": medians, "reference": "thesis", "times_s": times}, handle, indent=2
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
