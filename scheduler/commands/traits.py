"""`selfcam traits`: per-plant traits of every image, as one CSV."""

from __future__ import annotations

import argparse
import functools
import multiprocessing
import os
import statistics
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from scheduler.site import load_site
from scheduler.traits import (
    COLUMNS,
    BenchGeometry,
    area_errors,
    imaged_rows,
    measure_capture,
    site_geometry,
    write_traits,
)
from validation.problems import bad_input

NAME = "traits"
HELP = """Measure every image in a captures folder: the plant the policy centred
(never a neighbour), its projected area in pixels, in pixels at zoom level 0
and in mm² on the bench, its width and height in mm, where it sits in the frame,
how many neighbours are in view, and a quality flag with the reason when a
number should not be trusted (plant cut by the frame, not converged, best-frame
fallback, neighbour merged, exposure, a sidecar without its zoom level). mm²
come from the site's calibration, each image's pan, tilt and zoom, and the
site's [geometry] camera_height_m (on a simulated rig, its [sim] rig_height_m).
Images from the simulator also carry the true leaf area (truth_area_mm2).

Load it with pandas.read_csv("traits.csv", parse_dates=["night"]).

examples:
  selfcam traits --captures captures --out traits.csv
  selfcam traits --site configs/site.toml
  selfcam traits --captures captures --plantcv plantcv-results.json"""

PLANTCV_COLUMNS = ("plantcv_area_px", "plantcv_area_mm2")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--site",
        type=Path,
        help="site config, for the calibration, the geometry and the captures folder "
        "(default: $SELFCAM_SITE, configs/site.toml, else the example)",
    )
    parser.add_argument("--captures", type=Path, help="captures folder (default: the site's output)")
    parser.add_argument("--out", type=Path, help="the CSV (default: <captures>/traits.csv)")
    parser.add_argument(
        "--plantcv",
        type=Path,
        metavar="RESULTS.json",
        help="join PlantCV's areas from plantcv-run-workflow's results (docs/plantcv.md)",
    )
    parser.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="images measured at once (default: the CPU count)"
    )


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    captures = args.captures or site.output
    if not captures.is_dir():
        raise bad_input(captures, "no such captures folder", key="--captures")
    if args.jobs < 1:
        raise bad_input("--jobs", "must be 1 or more", value=args.jobs)
    rows = _measure_all(captures, imaged_rows(captures), site_geometry(site), args.jobs)
    columns: tuple[str, ...] = COLUMNS
    if args.plantcv:
        from scheduler.plantcv_results import join_plantcv, read_plantcv_areas

        rows = join_plantcv(rows, read_plantcv_areas(args.plantcv, captures))
        columns = COLUMNS + PLANTCV_COLUMNS
    out = args.out or captures / "traits.csv"
    write_traits(rows, out, columns)
    print(_summary(out, rows))
    return 0


def _measure_all(captures: Path, rows: list[dict], geometry: BenchGeometry, jobs: int) -> list[dict]:
    measure = functools.partial(measure_capture, captures, geometry=geometry)
    progress = dict(total=len(rows), unit="image", desc="traits", disable=None)
    if jobs == 1 or len(rows) < 8:
        return [measure(row) for row in tqdm(rows, **progress)]
    # spawned, not forked: the parent may hold threads (JAX, OpenCV) that a fork would copy mid-lock
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(tqdm(pool.map(measure, rows, chunksize=4), **progress))


def _summary(out: Path, rows: list[dict]) -> str:
    flagged = Counter(reason for row in rows if row["quality"] for reason in row["quality"].split("; "))
    lines = [
        f"{out}: {len(rows)} images of {len({r['plant_id'] for r in rows})} plants, "
        f"{sum(1 for r in rows if r['quality'])} flagged"
    ]
    lines += [f"  {count:4d} {reason}" for reason, count in flagged.most_common()]
    errors = area_errors(rows)
    if errors:
        lines.append(
            f"  area against the simulator's truth, {len(errors)} unflagged images: "
            f"median {statistics.median(errors):.1%}, worst {max(errors):.1%}"
        )
    return "\n".join(lines)
