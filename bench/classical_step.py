"""One classical policy step, with its colour thresholds and with the fitted
plant-pixel classifier, timed on the same frames in one run.

    python -m bench.classical_step [--frames 12] [--rounds 5] [--size 1280x720]

The frames are views of a photo bench (training plant sources) around its
plants at zoom 0–16. Each round times every frame once with each policy, in
turn; the table gives each policy's median milliseconds per frame and the
ratio of the medians, classical-pixels over classical.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from bench.photo_loop import camera_size
from rig.sim.world import View, World, WorldConfig
from selfcam_jax.policy import load_policy

ROSTER = [("A1", -6.0, -20.0), ("A2", 0.0, -20.0), ("A3", 6.0, -20.0)]
POLICIES = ("classical", "classical-pixels")


def frames(count: int, size: tuple[int, int], seed: int = 5) -> list[tuple[np.ndarray, int]]:
    """(frame, zoom level) pairs around the bench's plants."""
    width, height = size
    world = World.for_roster(ROSTER, seed=seed, config=WorldConfig(kind="photo", reference_width=width))
    rng = np.random.default_rng(seed)
    drawn = []
    for index in range(count):
        pan, tilt = world.centring_pose(ROSTER[index % len(ROSTER)][0], 7)
        zoom = int(rng.integers(0, 17))
        view = View(pan + rng.uniform(-3, 3), tilt + rng.uniform(-2, 2), zoom, width, height)
        drawn.append((world.render(view, 7, rng), zoom))
    return drawn


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--size", type=camera_size, default="1280x720", help="camera width x height")
    args = parser.parse_args(argv)
    views = frames(args.frames, args.size)
    policies = {name: load_policy(name) for name in POLICIES}
    for policy in policies.values():  # warm-up: caches, first allocations
        policy(*views[0])
    times: dict[str, list[float]] = {name: [] for name in POLICIES}
    for _ in range(args.rounds):
        for frame, zoom in views:
            for name, policy in policies.items():
                started = time.perf_counter()
                policy(frame, zoom)
                times[name].append((time.perf_counter() - started) * 1000)
    medians = {name: statistics.median(values) for name, values in times.items()}
    print(f"| policy | frames timed | median ms per step ({args.size[0]}x{args.size[1]}) |\n|---|---|---|")
    for name in POLICIES:
        print(f"| {name} | {len(times[name])} | {medians[name]:.1f} |")
    print(f"\nclassical-pixels / classical: {medians['classical-pixels'] / medians['classical']:.2f}")


if __name__ == "__main__":
    main()
