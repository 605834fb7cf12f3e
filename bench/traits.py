"""How well `selfcam traits` measures: the soak's simulated nights (the
example bench's plants with random faults: devices that drop out, broken
models, full disks, power cuts) imaged by the night code, then measured by
`selfcam traits` as a user runs it, and held against the simulator's true
leaf area of each plant on each night.

    python -m bench.traits --nights 30 --plants 8          # images them first (a few minutes a night)
    python -m bench.traits --captures /tmp/soak            # measures captures made before

Prints the error on the rows `selfcam traits` trusts (median and worst of
|area − truth| / truth), the flagged rows by reason, whether each plant's
measured area rises wherever its true area does, and the command's time
beside the time to merely read the same images (the reference, in the same run).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import cv2

from bench.soak import EXAMPLE_SITE, EarlierCaptures, soak
from scheduler.traits import nightly
from selfcam_jax.machine import describe, summary

NUMBERS = {"area_px", "area_px0", "area_mm2", "width_mm", "height_mm", "centroid_dx", "centroid_dy", "truth_area_mm2"}
GROWTH_STEP = 1.1  # a true area this much larger than the night before's is growth the measurement must show


def site_for(captures: Path, size: tuple[int, int], plants: int) -> Path:
    """The example site at the soak's frame size, pointing at the captures (what the soak imaged with)."""
    text = EXAMPLE_SITE.read_text()
    width, height = size
    text = text.replace("width = 1920", f"width = {width}").replace("height = 1080", f"height = {height}")
    text = text.replace("focal_px = 4800.0", f"focal_px = {4800.0 * width / 1920}")
    text = re.sub(r'^output = ".*"', f'output = "{captures.resolve()}"', text, flags=re.M)
    text = re.sub(
        r'^roster = ".*"', f'roster = "{(EXAMPLE_SITE.parent / "roster.example.toml").resolve()}"', text, flags=re.M
    )
    path = captures / "bench-site.toml"
    path.write_text(text)
    return path


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def read_images(captures: Path) -> float:
    """The reference: reading every image of the folder, nothing else."""
    start = time.perf_counter()
    for path in sorted(captures.glob("*/*.png")):
        cv2.imread(str(path))
    return time.perf_counter() - start


def load(path: Path) -> list[dict]:
    """traits.csv with its numbers as floats and empty cells as None."""
    with path.open(newline="") as handle:
        return [
            {key: (float(text) if key in NUMBERS else text) if text else None for key, text in row.items()}
            for row in csv.DictReader(handle)
        ]


def growth_check(rows: list[dict]) -> tuple[int, int]:
    """(pairs of consecutive trusted nights of a plant whose true area grew, of them those whose measured area grew)."""
    grew = followed = 0
    trusted = [row for row in nightly(rows) if not row["quality"] and row["area_mm2"]]
    for earlier, later in zip(trusted, trusted[1:]):
        if (
            earlier["plant_id"] == later["plant_id"]
            and later["truth_area_mm2"] > GROWTH_STEP * earlier["truth_area_mm2"]
        ):
            grew += 1
            followed += later["area_mm2"] > earlier["area_mm2"]
    return grew, followed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--captures", type=Path, help="measure these captures (made by this benchmark) instead")
    parser.add_argument("--out", type=Path, default=Path("/tmp/selfcam-traits-bench"), help="where to image")
    parser.add_argument("--nights", type=int, default=30)
    parser.add_argument("--plants", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--size", type=int, nargs=2, default=(1280, 720), metavar=("WIDTH", "HEIGHT"))
    args = parser.parse_args()
    captures = args.captures or args.out
    size = tuple(args.size)
    if args.captures is None:
        try:
            imaged = soak(args.nights, args.seed, captures, plants=args.plants, size=size)
        except EarlierCaptures as error:
            parser.exit(2, f"error: {error}; remove it, or measure them with --captures\n")
        print(f"imaged: {json.dumps(imaged['counts'])}", file=sys.stderr)
    site = site_for(captures, size, args.plants)
    out = captures / "traits.csv"
    reference = read_images(captures)
    seconds = timed([sys.executable, "-m", "scheduler.cli", "traits", "--site", str(site), "--out", str(out)])
    rows = load(out)
    trusted = [r for r in rows if not r["quality"] and r["area_mm2"] and r["truth_area_mm2"]]
    errors = sorted(abs(r["area_mm2"] - r["truth_area_mm2"]) / r["truth_area_mm2"] for r in trusted)
    reasons = Counter(reason for r in rows if r["quality"] for reason in str(r["quality"]).split("; "))
    grew, followed = growth_check(rows)
    print(f"machine: {summary(describe())}")
    print(f"captures: {captures} ({len(rows)} images of {len({r['plant_id'] for r in rows})} plants)")
    print("| measure | value |\n|---|---:|")
    print(f"| trusted rows | {len(trusted)} of {len(rows)} |")
    if errors:
        print(f"| median area error (trusted) | {statistics.median(errors):.1%} |")
        print(f"| worst area error (trusted) | {errors[-1]:.1%} |")
    print(f"| true growth the measurement followed | {followed} of {grew} |")
    print(f"| `selfcam traits` wall time | {seconds:.1f} s |")
    print(f"| reading the images alone (reference) | {reference:.1f} s, ratio {seconds / reference:.1f} |")
    print("flagged rows by reason (a row may have several):")
    for reason, count in reasons.most_common():
        print(f"  {count:4d}  {reason}")


if __name__ == "__main__":
    main()
