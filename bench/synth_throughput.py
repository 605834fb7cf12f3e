"""How fast `selfcam synth` makes images, and what 10 000 would take, with one
worker (the reference, measured in the same run) and with more.

    .venv/bin/python -m bench.synth_throughput                        # 500 images, 1 and 2 workers
    .venv/bin/python -m bench.synth_throughput --images 200 --width 320 --height 180 --json out.json

Each worker count makes the same recipe (same seed, so the same scenes) into
its own temporary folder. Reported: wall-clock images/s, the speed-up over one
worker, and the median CPU seconds per image over the scenes. OpenCV runs one
thread per worker, so CPU time is what an image costs on a free core even when
other work shares the machine; wall-clock equals it on an idle one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from selfcam_data.synth import synthesise
from selfcam_data.synth_recipe import SynthRecipe


def measure(recipe: SynthRecipe, workers: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="synth-bench-") as folder:
        started = time.perf_counter()
        report = synthesise(recipe, Path(folder) / "set", workers=workers)
        wall = time.perf_counter() - started
    per_scene = [s.cpu_seconds / s.images for s in report.scenes if s.images]
    return {
        "workers": workers,
        "images": report.images,
        "wall_s": wall,
        "images_per_s": report.images / wall,
        "cpu_s_per_image": statistics.median(per_scene),
        "minutes_for_10000_wall": 10000 / (report.images / wall) / 60,
        "minutes_for_10000_free_cores": 10000 * statistics.median(per_scene) / workers / 60,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=500)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--json", help="also write the numbers to this file")
    args = parser.parse_args(argv)
    recipe = SynthRecipe(images=args.images, seed=args.seed, width=args.width, height=args.height)
    rows = [measure(recipe, workers) for workers in args.workers]
    reference = rows[0]
    print(
        f"selfcam synth, {args.images} images stored at {args.width}×{args.height} "
        f"(rendered and labelled at {recipe.capture_width}×{recipe.capture_height}), seed {args.seed}"
    )
    print(
        f"{'workers':>7} {'images':>6} {'wall s':>7} {'images/s':>8} {'speed-up':>8} "
        f"{'CPU s/image':>11} {'10k min (wall)':>14} {'10k min (free cores)':>20}"
    )
    for row in rows:
        row["speedup_vs_first"] = row["images_per_s"] / reference["images_per_s"]
        print(
            f"{row['workers']:>7} {row['images']:>6} {row['wall_s']:>7.0f} {row['images_per_s']:>8.2f} "
            f"{row['speedup_vs_first']:>7.2f}× {row['cpu_s_per_image']:>11.3f} "
            f"{row['minutes_for_10000_wall']:>14.0f} {row['minutes_for_10000_free_cores']:>20.0f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
