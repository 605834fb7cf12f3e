"""`selfcam calibrate`: make the calibration JSON that `selfcam night` loads,
from chessboard photos or by sweeping the rig around a chessboard."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

from tqdm import tqdm

from rig.calibration import fit, recentring, sweep
from rig.calibration.model import Calibration
from rig.sim.chessboard import Chessboard, board_in_front
from rig.sim.world import View
from scheduler.rigs import BuiltRig, build_rig
from scheduler.roster import load_roster
from scheduler.site import Site, load_site
from validation.problems import bad_input

NAME = "calibrate"
HELP = """Calibrate the camera (thesis 5.1): find a chessboard in many views, fit the
camera matrix K and lens distortion with OpenCV, and work out the thesis's
degrees per pixel. Writes a JSON file (K, distortion, RMS, image size,
per-view residuals, degrees per pixel, rig id, date) for the site's
`calibration` key.

From photos (any camera; the folder's images must share one size):
  selfcam calibrate --images photos/ --pattern 9x6 --square 24.5 --out cal.json
On the rig (point the camera at a chessboard lying on the bench first; the
gimbal visits a grid of poses around it, then measures how well each
pixel-to-degree conversion recentres points across the frame):
  selfcam calibrate --site configs/site.toml --out cal.json
--pattern counts INNER corners (a board of 10x7 squares is 9x6)."""

DEFAULT_OUT = Path("calibration.json")
# The simulated rig's board lies where the head looks at this typical tilt.
SIM_BOARD_POSE = (0.0, -35.0)
# Degrees-per-pixel from views that are not pure camera rotations (hand-held
# photos) can be far from K's; beyond this share the user is told.
DPP_WARN_SHARE = 0.1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--images", type=Path, metavar="DIR", help="folder of chessboard photos")
    source.add_argument(
        "--site",
        type=Path,
        metavar="F",
        help="site config whose rig sweeps around a board (default when --images is not "
        "given: $SELFCAM_SITE, configs/site.toml, else configs/site.example.toml)",
    )
    parser.add_argument("--pattern", default="9x6", help="inner corners COLUMNSxROWS (default: 9x6)")
    parser.add_argument(
        "--square",
        type=float,
        default=24.5,
        help="side of one square, in mm on the rig (default: 24.5, the thesis board)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help=f"calibration JSON to write (default: the site's `calibration` path, else {DEFAULT_OUT})",
    )
    parser.add_argument("--rig-id", help="rig id to record (default: the site's, or the photo folder's name)")
    parser.add_argument(
        "--poses",
        type=int,
        default=sweep.DEFAULT_POSES,
        help=f"rig: at least this many poses to visit (default: {sweep.DEFAULT_POSES})",
    )
    parser.add_argument(
        "--centre",
        metavar="PAN,TILT",
        help="rig: pose that centres the board (default: where the head stands; "
        f"simulated rig: {SIM_BOARD_POSE[0]:g},{SIM_BOARD_POSE[1]:g})",
    )
    parser.add_argument("--frames", type=Path, metavar="DIR", help="rig: also save every captured frame here")
    parser.add_argument("--no-check", action="store_true", help="rig: skip the recentring measurement")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    pattern = fit.Pattern.parse(args.pattern, args.square)
    progress = _progress(args.quiet)
    if args.images is not None:
        calibration = fit.calibrate_images(
            args.images, pattern, rig_id=args.rig_id or args.images.resolve().name, progress=progress
        )
        _save(calibration, args.out or DEFAULT_OUT)
    else:
        site = load_site(args.site)
        _calibrate_site(site, pattern, args, args.out or site.calibration_path or DEFAULT_OUT, progress)
    return 0


def _save(calibration: Calibration, out: Path) -> None:
    calibration.save(out)
    print(summary(calibration))
    print(f"wrote {out}")


def _progress(quiet: bool):
    def wrap(items):
        return items if quiet else tqdm(items, unit="view", leave=False)

    return wrap


def _calibrate_site(site: Site, pattern: fit.Pattern, args: argparse.Namespace, out: Path, progress) -> None:
    """Sweep, save the calibration, then (unless --no-check) measure how well
    each conversion recentres and save again with the measurements."""
    if args.poses < 9:
        raise bad_input("command line", "needs at least 9 poses (a 3×3 grid)", key="--poses", value=args.poses)
    centre = _parse_centre(args.centre)
    built = build_rig(site, load_roster(site.roster_path, site.limits), day=0, require_calibration=False)
    try:
        if built.simulated:
            centre = centre or SIM_BOARD_POSE
            _lay_board(built, pattern, centre)
        calibration, views = sweep.calibrate_on_rig(
            built.rig,
            pattern,
            centre=centre,
            count=args.poses,
            rig_id=args.rig_id or site.rig_id,
            source=f"site:{site.path.resolve()}",
            frames_dir=args.frames,
            progress=progress,
        )
        _save(calibration, out)
        if args.no_check:
            return
        measured = recentring.measure_recentring(built.rig, calibration, pattern, views, progress=progress)
        print("recentring measured on the rig (motor steps left to go; conversions: ray, atan, thesis):")
        print(recentring.recentring_table(measured))
        extra = {**calibration.extra, "recentring_measured": recentring.recentring_json(measured)}
        if built.simulated:
            extra["recentring_truth"] = _print_truth(built, calibration)
        dataclasses.replace(calibration, extra=extra).save(out)
        print(f"added the recentring measurements to {out}")
    finally:
        built.close()


def _parse_centre(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        pan, tilt = (float(v) for v in text.split(","))
    except ValueError:
        raise bad_input("command line", "must be PAN,TILT in degrees, e.g. 0,-35", key="--centre", value=text) from None
    if not (math.isfinite(pan) and math.isfinite(tilt)):
        raise bad_input("command line", "must be finite degrees", key="--centre", value=text)
    return pan, tilt


def _lay_board(built: BuiltRig, pattern: fit.Pattern, centre: tuple[float, float]) -> None:
    """Simulated rig: print the board and lay it on the bench where the head looks at ``centre``."""
    camera = built.rig.camera  # a SimCamera: the rig is simulated
    board = Chessboard(pattern.columns, pattern.rows, square_m=pattern.square / 1000.0)
    try:
        camera.world = board_in_front(camera.world, board, *centre)
    except ValueError as error:
        raise bad_input("command line", str(error), key="--centre", value=f"{centre[0]:g},{centre[1]:g}") from None


def _print_truth(built: BuiltRig, calibration: Calibration) -> dict[str, list[dict]]:
    """Simulated rig: each conversion against the exact centring pose, from the
    simulator's true camera matrix, level and at the board's typical tilt."""
    camera = built.rig.camera
    width, height = camera.resolution
    true_K = camera.world.camera_matrix(View(0.0, 0.0, 0, width, height))
    f = true_K[0, 0]
    print(
        f"simulator truth: f = {f:.1f} px; recovered fx {calibration.K[0, 0] / f - 1:+.3%}, "
        f"fy {calibration.K[1, 1] / f - 1:+.3%}"
    )
    tables = {}
    for tilt in (0.0, SIM_BOARD_POSE[1]):
        errors = recentring.recentring_errors(calibration, true_K, width, height, 0.0, tilt, built.rig.gimbal.steps)
        print(f"conversion error against the truth at pan 0°, tilt {tilt:g}° (motor steps):")
        print(recentring.recentring_table(errors))
        tables[f"tilt {tilt:g}"] = recentring.recentring_json(errors)
    return tables


def summary(calibration: Calibration) -> str:
    """What a user checks after calibrating."""
    K, extra = calibration.K, calibration.extra
    std = extra.get("K_std", [math.nan] * 4)
    views = extra.get("per_view", [])
    worst = sorted(views, key=lambda v: v["rms_px"], reverse=True)[:3]
    lines = [
        f"calibration {calibration.id}: {calibration.image_size[0]}×{calibration.image_size[1]}, "
        f"{len(views)} views, RMS reprojection {calibration.rms:.3f} px",
        f"  fx {K[0, 0]:.2f} ± {std[0]:.2f}  fy {K[1, 1]:.2f} ± {std[1]:.2f}  "
        f"cx {K[0, 2]:.2f} ± {std[2]:.2f}  cy {K[1, 2]:.2f} ± {std[3]:.2f} px",
        "  distortion " + ", ".join(f"{d:+.4f}" for d in calibration.dist),
        "  worst views: " + ", ".join(f"{v['name']} {v['rms_px']:.2f} px" for v in worst),
    ]
    if extra.get("skipped"):
        lines.append(f"  no board found in {len(extra['skipped'])}: " + ", ".join(extra["skipped"]))
    lines += _dpp_lines(calibration)
    return "\n".join(lines)


def _dpp_lines(calibration: Calibration) -> list[str]:
    thesis, from_K = calibration.degrees_per_pixel, calibration.extra.get("degrees_per_pixel_from_K")
    reference = f"; from K at the centre: x {from_K[0]:.5f}, y {from_K[1]:.5f}" if from_K else ""
    if thesis is None:
        return [
            f"  degrees per pixel (thesis method): not measured, the board moved less than "
            f"{fit.MIN_SHIFT_FRACTION:.0%} of the image along an axis{reference}"
        ]
    lines = [f"  degrees per pixel (thesis method): x {thesis[0]:.5f}, y {thesis[1]:.5f}{reference}"]
    if "degrees_per_pixel_gimbal" in calibration.extra:
        gimbal = calibration.extra["degrees_per_pixel_gimbal"]
        lines.append(f"  degrees per pixel of gimbal travel: pan {gimbal[0]:.5f}, tilt {gimbal[1]:.5f}")
    if from_K and any(abs(t / k - 1) > DPP_WARN_SHARE for t, k in zip(thesis, from_K)):
        lines.append(
            "  note: the thesis's degrees per pixel assumes views that differ by turning the camera "
            "about its centre (the on-rig sweep); these differ from K's by more than "
            f'{DPP_WARN_SHARE:.0%}, so keep conversion = "ray" in the site config'
        )
    return lines
