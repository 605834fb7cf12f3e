"""`selfcam label`: auto-label photographs from a folder of centred images and
a folder of offset images (thesis 3.1.4.2)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rig.zoom import Z_MAX
from selfcam_data.autolabel import RowInfo, label_folders, plan_pairs
from selfcam_data.labels import ID_PATTERN, SOURCES, SUBSETS, append_labels, write_labels
from validation.problems import BadInput, Problem

NAME = "label"
HELP = """Label offset photos against their centred photo (SIFT matches, a robust
homography fit, evaluated at the centre; docs/labels.md) and write the labels CSV.

File names pair them: centred/<object>.jpg (or <object>@<scene>.jpg) goes with
offset/<object>_<anything>.jpg (or <object>@<scene>_<anything>.jpg).
Every image that gets no row is reported with the reason (exit 2); the rows
that could be made are still written. No label is ever made up.

examples:
  selfcam label --centred shoot/centred --offset shoot/offset --out shoot/labels.csv
  selfcam label --centred glasshouse/centred --offset glasshouse/offset --out labels.csv \\
      --append --plant --zoom 5 --subset test --scene glasshouse-2"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--centred", type=Path, required=True, help="folder of centred images")
    parser.add_argument("--offset", type=Path, required=True, help="folder of offset images")
    parser.add_argument("--out", type=Path, required=True, help="labels CSV to write")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true", help="add the rows to an existing CSV")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing CSV")
    parser.add_argument(
        "--scene",
        help="scene id for centred images named without @<scene> (default: the name of the folder holding --centred)",
    )
    parser.add_argument("--subset", choices=SUBSETS, default="train", help="default: train")
    parser.add_argument("--plant", action="store_true", help="the subjects are plants (is_plant = 1)")
    parser.add_argument(
        "--zoom",
        type=int,
        default=0,
        help=f"zoom level 0..{Z_MAX} of the optimal (centred) view, inherited by its offset images (default: 0)",
    )
    parser.add_argument("--source", choices=[s for s in SOURCES if s != "sim"], default="phone", help="default: phone")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    scene = args.scene or args.centred.resolve().parent.name
    _check_arguments(args, scene)
    info = RowInfo(scene_id=scene, subset=args.subset, is_plant=args.plant, zoom=args.zoom, source=args.source)
    plan = plan_pairs(args.centred, args.offset)
    if plan.ignored:
        print(
            f"note: {len(plan.ignored)} file(s) that are not images were left alone: "
            f"{', '.join(str(p) for p in plan.ignored)}",
            file=sys.stderr,
        )
    result = label_folders(plan, args.out, info, progress=not args.no_progress)
    offsets = sum(1 for row in result.rows if row.centred_image)
    if result.rows:
        (append_labels if args.append else write_labels)(args.out, result.rows)
        print(
            f"{args.out}: {'added' if args.append else 'wrote'} {len(result.rows)} rows "
            f"({len(result.rows) - offsets} centred, {offsets} offset)"
        )
    else:
        print(f"{args.out}: not written, no image could be labelled")
    if result.problems:
        print(f"{len(result.problems)} image(s) without a row, each listed below", file=sys.stderr)
    if result.problems:
        raise BadInput(result.problems)
    return 0


def _check_arguments(args: argparse.Namespace, scene: str) -> None:
    problems = []
    for option, folder in (("--centred", args.centred), ("--offset", args.offset)):
        if not folder.is_dir():
            problems.append(Problem("command line", "must be an existing folder", key=option, value=str(folder)))
    if not 0 <= args.zoom <= Z_MAX:
        problems.append(Problem("command line", f"must be 0..{Z_MAX}", key="--zoom", value=args.zoom))
    if args.out.exists() and not (args.append or args.overwrite):
        problems.append(
            Problem(
                "command line",
                "exists; pass --append to add to it or --overwrite to replace it",
                key="--out",
                value=str(args.out),
            )
        )
    if not ID_PATTERN.fullmatch(scene):
        where = "" if args.scene else " (the name of the folder holding --centred; pass --scene)"
        problems.append(
            Problem(
                "command line",
                f"a scene id must be letters, digits, '.', '_' or '-'{where}",
                key="--scene",
                value=scene,
            )
        )
    if problems:
        raise BadInput(problems)
