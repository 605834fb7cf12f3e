"""How far the offset labels (rig/offsets.py) are from the truth, over many
pairs of views at random pan/tilt, for the table in docs/labels.md.

Pairs come from two sources with an exact answer: views of a rotating pinhole
camera rendered from real photographs (bench/rotation_pairs.py) and the
project's simulated world (rig/sim/world.py). Each pair is labelled by the
homography fit and, where both images have one size, by the thesis's plain
mean of match displacements, from the same matches.

    .venv/bin/python -m bench.offsets_accuracy              # the docs' table (~30 min on one core)
    .venv/bin/python -m bench.offsets_accuracy --quick      # 5 pairs a row, a smoke run
    .venv/bin/python -m bench.offsets_accuracy --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np
from tqdm import tqdm

from bench import rotation_pairs as rp
from rig.offsets import OffsetSettings, detect_features, estimate_from_matches, match_features

# (source, setup, scene, pairs): the target is the first two rows.
ROWS = [
    ("photos", "rig 1280×720", "cluttered", 200),
    ("photos", "rig 1280×720", "plain", 200),
    ("photos", "rig 1280×720", "blank", 20),
    ("sim", "rig 1280×720", "cluttered", 60),
    ("sim", "rig 1280×720", "plain", 60),
    ("photos", "rig 1280×720, lens k1 = -0.2", "cluttered", 40),
    ("photos", "rig 1920×1080", "cluttered", 40),
    ("photos", "rig 1920×1080", "plain", 40),
    ("photos", "phone 2048×1536", "cluttered", 40),
    ("photos", "phone 2048×1536", "plain", 40),
    ("photos", "phone 1000×750", "cluttered", 40),
    ("photos", "phone 1000×750", "plain", 40),
    ("photos", "phone 2048×1536 → phone 1000×750", "cluttered", 30),
    ("photos", "phone 2048×1536 (2× tele) → rig 1920×1080", "cluttered", 30),
    ("photos", "rig 1920×1080 → phone 1000×750 (2× tele)", "cluttered", 30),
]
SIM_PAIRS_PER_SUBJECT = 4
SIM_DAY = 20
WRONG_PX = 2.0  # a label this far off counts as wrong even when it was accepted


@dataclass
class RowResult:
    source: str
    setup: str
    scene: str
    errors: list[float] = field(default_factory=list)  # accepted homography labels, px
    mean_errors: list[float] = field(default_factory=list)  # thesis method, px
    failures: int = 0
    mean_failures: int = 0
    skipped: list[str] = field(default_factory=list)  # pairs the simulator could not render
    seconds: float = 0.0

    @property
    def pairs(self) -> int:
        return len(self.errors) + self.failures

    def summary(self) -> dict:
        return {
            "source": self.source,
            "setup": self.setup,
            "scene": self.scene,
            "pairs": self.pairs,
            "failure_rate": self.failures / self.pairs if self.pairs else math.nan,
            **_stats("", self.errors),
            "wrong": sum(e > WRONG_PX for e in self.errors),
            **_stats("mean_", self.mean_errors),
            "mean_failures": self.mean_failures,
            "skipped": self.skipped,
            "seconds_per_pair": self.seconds / max(self.pairs, 1),
        }


def _stats(prefix: str, errors: list[float]) -> dict:
    if not errors:
        return {f"{prefix}median_px": None, f"{prefix}p95_px": None, f"{prefix}max_px": None}
    values = np.asarray(errors)
    return {
        f"{prefix}median_px": float(np.median(values)),
        f"{prefix}p95_px": float(np.percentile(values, 95)),
        f"{prefix}max_px": float(values.max()),
    }


def photo_pairs(setup_name: str, scene: str, count: int, seed: int) -> Iterator[rp.Pair]:
    library, rng = rp.PhotoLibrary(), np.random.default_rng([seed, sum(map(ord, setup_name + scene))])
    for _ in range(count):
        yield rp.make_pair(rp.SETUPS[setup_name], scene, rng, library)


def sim_pairs(setup_name: str, scene: str, count: int, seed: int, skipped: list[str]) -> Iterator[rp.Pair]:
    """Pairs framing each subject of random simulated scenes; pan ±8°, tilt ±5°."""
    view = rp.SETUPS[setup_name].centred
    rng = np.random.default_rng([seed, 7])
    made, world_seed = 0, seed * 1000
    while made < count:
        world_seed += 1
        for subject_id, world in _sim_subjects(world_seed, scene, skipped):
            for _ in range(min(SIM_PAIRS_PER_SUBJECT, count - made)):
                pan, tilt = rng.uniform(-8.0, 8.0), rng.uniform(-5.0, 5.0)
                try:
                    pair = rp.sim_world_pair(world, subject_id, SIM_DAY, pan, tilt, view.width, view.height, rng)
                except cv2.error as error:
                    skipped.append(f"world {world_seed}: {str(error).splitlines()[0]}")
                    return
                made += 1
                yield pair


def _sim_subjects(world_seed: int, scene: str, skipped: list[str]):
    """(subject id, world) for each subject of one random scene; a world the
    simulator fails to build is listed under ``skipped``, not hidden."""
    from rig.sim.world import World, WorldConfig

    try:
        world = World.random_scene(world_seed, WorldConfig(cluttered=scene == "cluttered"))
    except cv2.error as error:
        skipped.append(f"world {world_seed}: {str(error).splitlines()[0]}")
        return []
    return [(subject.id, world) for subject in world.subjects()]


def measure_row(source: str, setup_name: str, scene: str, count: int, seed: int, settings: OffsetSettings) -> RowResult:
    result = RowResult(source, setup_name, scene)
    pairs = (
        photo_pairs(setup_name, scene, count, seed)
        if source == "photos"
        else sim_pairs(setup_name, scene, count, seed, result.skipped)
    )
    start = time.perf_counter()
    for pair in tqdm(pairs, total=count, desc=f"{source} {setup_name} {scene}", leave=False):
        score_pair(pair, settings, result)
    result.seconds = time.perf_counter() - start
    return result


def score_pair(pair: rp.Pair, settings: OffsetSettings, result: RowResult) -> None:
    matches = match_features(detect_features(pair.centred, settings), detect_features(pair.offset, settings), settings)
    true_x, true_y = pair.truth
    estimate = estimate_from_matches(matches, settings=settings)
    if estimate.ok:
        result.errors.append(math.hypot(estimate.x_px - true_x, estimate.y_px - true_y))
    else:
        result.failures += 1
    if matches.centred_size == matches.offset_size:
        mean = estimate_from_matches(matches, method="mean", settings=settings)
        if mean.ok:
            result.mean_errors.append(math.hypot(mean.x_px - true_x, mean.y_px - true_y))
        else:
            result.mean_failures += 1


def markdown(summaries: list[dict]) -> str:
    def px(value: float | None) -> str:
        return "–" if value is None else f"{value:.2f}"

    lines = [
        "| source | cameras | scene | pairs | failed | median px | p95 px | max px | > 2 px "
        "| thesis mean: median px | p95 px | max px |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in summaries:
        lines.append(
            f"| {s['source']} | {s['setup']} | {s['scene']} | {s['pairs']} | "
            f"{100 * s['failure_rate']:.1f} % | {px(s['median_px'])} | {px(s['p95_px'])} | "
            f"{px(s['max_px'])} | {s['wrong']} | {px(s['mean_median_px'])} | "
            f"{px(s['mean_p95_px'])} | {px(s['mean_max_px'])} |"
        )
    return "\n".join(lines)


def target_verdict(summaries: list[dict]) -> str:
    """The project's accuracy target at 1280×720: median ≤ 0.5 px, worst ≤ 2 px, no failures on textured scenes."""
    rows = [s for s in summaries if s["setup"] == "rig 1280×720" and s["scene"] == "cluttered"]
    if not rows:
        return "target (1280×720 cluttered): not measured in this run"
    ok = all(s["pairs"] and s["failure_rate"] == 0 and s["median_px"] <= 0.5 and s["max_px"] <= 2.0 for s in rows)
    return f"target (1280×720 cluttered: median <= 0.5 px, max <= 2 px, no failures): {'met' if ok else 'NOT met'}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="5 pairs a row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", default="", help="run only rows whose cameras contain this text")
    parser.add_argument("--json", help="also write the numbers to this file")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    summaries = []
    for source, setup_name, scene, count in ROWS:
        if args.only not in setup_name:
            continue
        result = measure_row(source, setup_name, scene, 5 if args.quick else count, args.seed, OffsetSettings())
        summaries.append(result.summary())
        print(markdown(summaries[-1:]).splitlines()[-1], flush=True)
        for problem in sorted(set(result.skipped)):
            print(f"  skipped: {problem}", file=sys.stderr)
    print()
    print(markdown(summaries))
    print(target_verdict(summaries))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(summaries, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
