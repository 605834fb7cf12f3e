"""`selfcam collect`: the thesis capture program (3.1) on the site's rig."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from scheduler.rigs import BuiltRig, build_rig
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_data.collect import (
    CollectionAborted,
    CollectSettings,
    ObjectInfo,
    ObjectResult,
    OffsetBounds,
    collect_object,
)
from selfcam_data.collect_ui import TerminalOperator, keys_from
from selfcam_data.labels import ID_PATTERN, SUBSETS, append_labels, read_labels
from selfcam_data.layout import PREVIEW_PNG, Layout
from selfcam_data.synth import SimOperator, SimWitness
from validation.problems import BadInput, Problem, bad_input

NAME = "collect"
HELP = """Collect labelled images of one object (thesis 3.1). You centre the object with
the jog keys while watching the preview image (it refreshes after every key),
pick its zoom by previewing n × 5 % crops, and press Enter; the rig then visits
--offsets random offsets around that pose, captures each and labels it by SIFT
against the centred image (an offset that cannot be labelled is replaced by a
new one, and reported). Then it asks you to turn the object round and repeats.
On the simulated rig the world's truth centres and frames the object.

Rows are added to DIR/labels.csv, images go to DIR/images/<scene>/ (see
docs/datasets.md). Keys: arrows or WASD move by the step, +/- change the
step, z/x zoom the preview in/out, Enter accepts, q quits. Not at a terminal,
keys are read one per line from stdin (e.g. "right", "+", "z", "" for Enter).

examples:
  selfcam collect --site configs/site.toml --object mug01 --scene kitchen --out data/rig-set
  selfcam collect --site configs/site.example.toml --object p01 --out data/sim-collect --day 5"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--site",
        type=Path,
        help="site config (default: $SELFCAM_SITE, configs/site.toml, else configs/site.example.toml)",
    )
    parser.add_argument(
        "--roster", type=Path, help="roster (default: the site's); an object on it starts at its stored position"
    )
    parser.add_argument("--object", required=True, help="object id (letters, digits, '.', '_', '-')")
    parser.add_argument("--out", type=Path, required=True, help="data set folder")
    parser.add_argument("--scene", help="scene id (default: the site's name)")
    parser.add_argument("--subset", choices=SUBSETS, default="train", help="default: train")
    parser.add_argument("--plant", action="store_true", help="the object is a plant (the simulated rig knows)")
    parser.add_argument("--offsets", type=int, default=12, help="offset images per angle (default 12)")
    parser.add_argument("--angles", type=int, default=2, help="angles, the object turned between them (default 2)")
    parser.add_argument(
        "--attempts", type=int, default=5, help="offsets tried in place of one that cannot be labelled (default 5)"
    )
    parser.add_argument(
        "--pan-bound",
        type=float,
        help="offsets within ± this many degrees of pan (default: from the calibration and --reach)",
    )
    parser.add_argument("--tilt-bound", type=float, help="offsets within ± this many degrees of tilt")
    parser.add_argument(
        "--reach",
        type=float,
        default=0.9,
        help="default bounds put the centred point at most this far out (1 = the edge; default 0.9)",
    )
    parser.add_argument("--width", type=int, help="store images at this width (default: as captured)")
    parser.add_argument("--height", type=int, help="store images at this height")
    parser.add_argument(
        "--operator",
        choices=("auto", "keys", "truth"),
        default="auto",
        help="who centres: keys (you), truth (simulated rig only); auto: truth when simulated",
    )
    parser.add_argument("--preview", type=Path, help="live preview image (default: DIR/preview.png)")
    parser.add_argument("--step", type=float, default=1.0, help="starting jog step in degrees (default 1)")
    parser.add_argument("--day", type=int, default=0, help="simulated rig: days since planting (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random offsets (default 0)")


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    roster = load_roster(args.roster or site.roster_path, site.limits)
    scene = args.scene or site.name
    layout = Layout(args.out, _store_size(args))
    _check_arguments(args, scene, layout)
    built = build_rig(site, roster, args.day)
    try:
        result = _collect(args, built, roster, scene, layout)
    except CollectionAborted as error:
        print(f"stopped: {error}; nothing was added to {layout.csv}", file=sys.stderr)
        return 1
    finally:
        built.close()
    if result.rows:
        append_labels(layout.csv, result.rows)
    for problem in result.problems:
        print(f"note: {problem}", file=sys.stderr)
    print(
        f"{layout.csv}: added {len(result.rows)} of {result.wanted} images of {args.object} "
        f"({result.failed_attempts} offsets could not be labelled and were replaced)"
    )
    return 0 if result.complete else 1


def _collect(args: argparse.Namespace, built: BuiltRig, roster, scene: str, layout: Layout) -> ObjectResult:
    rig, camera = built.rig, built.rig.camera
    simulated = built.simulated
    use_truth = args.operator == "truth" or (args.operator == "auto" and simulated)
    if use_truth and not simulated:
        raise bad_input("command line", "the truth operator needs the simulated rig", key="--operator", value="truth")
    if simulated:
        _check_subject(camera.world, args.object)
    stored = next((p for p in roster.plants if p.id == args.object), None)
    if stored:
        rig.move_to(stored.pan, stored.tilt, 0)
    is_plant = camera.world.subject(args.object).is_plant if simulated else args.plant
    info = ObjectInfo(args.object, scene, args.subset, is_plant, "sim" if simulated else "rig")
    settings = CollectSettings(
        args.offsets, args.angles, args.attempts, OffsetBounds(args.pan_bound, args.tilt_bound, args.reach)
    )
    width, height = camera.resolution
    common = dict(
        camera_matrix=built.calibration.camera_matrix(width, height),
        witness=SimWitness(camera, args.object) if simulated else None,
    )
    rng = np.random.default_rng(args.seed)
    if use_truth:
        return collect_object(rig, SimOperator(camera.world, camera.day), info, settings, layout, rng, **common)
    with keys_from(sys.stdin) as keys:
        operator = TerminalOperator(
            keys, args.preview or args.out / PREVIEW_PNG, say=lambda text: print(text, file=sys.stderr), step=args.step
        )
        return collect_object(rig, operator, info, settings, layout, rng, **common)


def _store_size(args: argparse.Namespace) -> tuple[int, int] | None:
    if (args.width is None) != (args.height is None):
        raise bad_input("command line", "--width and --height are given together", key="--width", value=args.width)
    return (args.width, args.height) if args.width else None


def _check_arguments(args: argparse.Namespace, scene: str, layout: Layout) -> None:
    problems = []

    def bad(key: str, value, message: str) -> None:
        problems.append(Problem("command line", message, key=key, value=value))

    for key, value in (("--object", args.object), ("--scene", scene)):
        if not ID_PATTERN.fullmatch(value):
            bad(key, value, "must be letters, digits, '.', '_' or '-', starting with a letter or digit")
    for key, value, low in (
        ("--offsets", args.offsets, 0),
        ("--angles", args.angles, 1),
        ("--attempts", args.attempts, 1),
        ("--day", args.day, 0),
    ):
        if value < low:
            bad(key, value, f"must be {low} or more")
    for key, value in (("--pan-bound", args.pan_bound), ("--tilt-bound", args.tilt_bound)):
        if value is not None and not 0 < value <= 90:
            bad(key, value, "must be in (0, 90] degrees")
    if not 0.05 <= args.reach <= 1:
        bad("--reach", args.reach, "must be in [0.05, 1]")
    if layout.csv.exists():
        taken = {row.object_id for row in read_labels(layout.csv) if row.scene_id == scene}
        if args.object in taken:
            bad(
                "--object",
                args.object,
                f"already collected in scene {scene!r} of {layout.csv}; use another --object or --scene",
            )
    if problems:
        raise BadInput(problems)


def _check_subject(world, object_id: str) -> None:
    subjects = [s.id for s in world.subjects()]
    if object_id not in subjects:
        raise bad_input(
            "command line",
            f"no such subject on the simulated bench; it holds {', '.join(subjects)} (the roster's plants)",
            key="--object",
            value=object_id,
        )
