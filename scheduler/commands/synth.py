"""`selfcam synth`: a synthetic data set from the simulated rig, made through
the capture program's own code path (selfcam_data/synth.py, docs/datasets.md)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import fields, replace
from pathlib import Path

from tqdm import tqdm

from selfcam_data.check import check_dataset
from selfcam_data.layout import LABELS_CSV, REPORT_JSON
from selfcam_data.synth import SynthReport, synthesise
from selfcam_data.synth_recipe import SynthRecipe
from validation.problems import BadInput, bad_input

NAME = "synth"
HELP = """Make a labelled data set with the simulated rig: random scenes of plants and
everyday objects (cluttered and plain), each subject centred by the world's
truth, its zoom picked by the framing rule, then K random offsets per angle
labelled by SIFT against the centred image (true offsets beside them) and the
subject's saliency mask saved beside every image. Object-level split: whole
scenes held out as test, the rest split train/val 75:25 by object.

Writes DIR/labels.csv, DIR/images/, DIR/masks/, DIR/recipe.json (rebuilds the
set exactly) and DIR/report.json (counts, label error, timing). Run the same
command again to resume an interrupted set.

examples:
  selfcam synth --out data/synth --images 10000 --width 640 --height 360 --seed 0 --workers 2
  selfcam synth --out data/heldout --images 800 --seed 1 --test-share 1
  selfcam synth --out data/lab --images 9000 --world mixed --subjects plants --max-subjects 4
  selfcam synth --out data/roster --images 4000 --world mixed --subjects roster
  selfcam synth --out data/copy --recipe data/synth/recipe.json
  selfcam synth --out data/synth --verify"""

HELPS = {
    "images": "images to plan (whole scenes, so a few more; default 1000)",
    "seed": "seed of every random draw (default 0); another seed gives other scenes and objects",
    "width": "stored image width (default 640)",
    "height": "stored image height (default 360)",
    "capture_width": "width images are rendered and SIFT-labelled at (default 640)",
    "capture_height": "height images are rendered and labelled at (default 360)",
    "offsets": "offset images per object and angle (default 12)",
    "angles": "angles per object, the object turned between them (default 2)",
    "attempts": "offsets tried in place of one that cannot be labelled (default 5)",
    "reach": "offsets put the centred point at most this far out (1 = the edge; default 0.9)",
    "plain_share": "share of uncluttered scenes (default 0.3)",
    "plant_share": "share of subjects that are plants (default 0.5)",
    "test_share": "share of scenes held out as test (default 0.1; 1 = a test-only set)",
    "val_share": "share of the other scenes' objects in val (default 0.25)",
    "max_subjects": "subjects per scene, 1 to this (default 3)",
    "max_day": "growth days drawn from 0..this (default 20)",
    "world": "procedural (drawn plants), photo (real plant photographs, training sources only) or mixed "
    "(each scene one or the other, half and half; default procedural)",
    "subjects": "any (plants and everyday objects), plants (a lab bench: plants only, neighbours at a "
    "roster's spacing, everyday objects as distractors, every label about the plant nearest the centre) "
    "or roster (the night's own bench: rows of pots from a drawn roster, one lens per scene, labelled "
    "like plants; default any)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="data set folder")
    parser.add_argument("--recipe", type=Path, help="start from this recipe.json (flags given override it)")
    parser.add_argument("--verify", action="store_true", help="only check the set in --out and report problems")
    for f in fields(SynthRecipe):
        if f.name in HELPS:
            parser.add_argument(
                "--" + f.name.replace("_", "-"), dest=f.name, type=type(f.default), default=None, help=HELPS[f.name]
            )
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="processes, one scene each at a time (default: 2, or 1 on one core)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.verify:
        return _verify(args.out)
    if args.workers < 1:
        raise bad_input("command line", "must be 1 or more", key="--workers", value=args.workers)
    recipe = _recipe(args)
    with tqdm(total=None, unit="image", desc="synth", disable=args.no_progress, file=sys.stderr) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        report = synthesise(recipe, args.out, workers=args.workers, progress=progress)
    print(summary(report, args.out, args.workers))
    for scene in report.failed:
        print(f"error: scene {scene.scene_id} failed:\n{scene.error}", file=sys.stderr)
    for problem in report.problems:
        print(f"error: {problem}", file=sys.stderr)
    return 1 if report.failed or report.problems else 0


def _recipe(args: argparse.Namespace) -> SynthRecipe:
    base = SynthRecipe()
    if args.recipe:
        try:
            data = json.loads(args.recipe.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise bad_input(args.recipe, "recipe file not found") from None
        except json.JSONDecodeError as error:
            raise bad_input(args.recipe, f"is not JSON: {error.msg}", line=error.lineno) from None
        base = SynthRecipe.from_json(data, str(args.recipe))
    given = {f.name: getattr(args, f.name) for f in fields(SynthRecipe) if getattr(args, f.name, None) is not None}
    recipe = replace(base, **given)
    recipe.check("command line")
    return recipe


def _verify(out: Path) -> int:
    if not (out / LABELS_CSV).exists():
        raise bad_input(out, f"holds no {LABELS_CSV}")
    problems = check_dataset(out)
    if problems:
        raise BadInput(problems)
    print(f"{out}: labels, images, masks and centred partners all check out")
    return 0


def summary(report: SynthReport, out: Path, workers: int) -> str:
    data = json.loads((out / REPORT_JSON).read_text())
    rate = report.images_per_second
    lines = [
        f"{out}: {data['images']} images of {data['objects']} objects in {data['scenes']} scenes "
        f"({data['plants']} of plants); images per subset {data['subsets']}, objects {data['objects_per_subset']}",
        f"zoom levels {data['zoom_levels']}",
        f"offsets tried whose label could not be measured (each reported, none kept): {data['failed_attempts']}",
    ]
    error = data["label_error_px"]
    if error["median"] is not None:
        lines.append(
            f"SIFT label against truth: median {error['median']:.2f} px, 95th percentile "
            f"{error['p95']:.2f} px (at {report.recipe.width}×{report.recipe.height})"
        )
    if report.made_now:
        free = 10000 * report.cpu_seconds_per_image / workers / 60
        lines.append(
            f"this run: {report.made_now} images in {report.seconds:.0f} s with {workers} worker(s), "
            f"{rate:.2f} images/s (10 000 images ≈ {10000 / rate / 60:.0f} min at this rate); "
            f"{report.cpu_seconds_per_image:.2f} CPU s per image (≈ {free:.0f} min on {workers} free core(s))"
        )
    return "\n".join(lines)
