"""`selfcam rig check`: the first command after wiring a rig."""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cameras import CameraError
from rig.gimbal import GimbalError
from validation.problems import BadInput
from scheduler.rigs import build_rig
from scheduler.roster import Roster
from scheduler.site import load_site

NAME = "rig"
HELP = """Talk to the rig a site config describes.

  check   connect to the camera and the gimbal; print the firmware and its
          version, the position and state, a test frame's size and the
          calibration in use, and say what is wrong if anything is

examples:
  selfcam rig check --site configs/site.toml
  selfcam rig check --site configs/site.toml --frame /tmp/test-frame.png"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = actions.add_parser("check", help="connect and report on camera, gimbal and calibration")
    check.add_argument("--site", type=Path, help="site config (default: as for `night`)")
    check.add_argument("--frame", type=Path, help="also save the test frame here")


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    print(f"site {site.name} ({site.path}), rig {site.rig_id}: gimbal {site['gimbal']['backend']}, "
          f"camera {site['camera']['backend']}")
    built = build_rig(site, Roster(site.path, ()), day=0, require_calibration=False)
    problems: list[str] = []
    try:
        _report("gimbal", built.rig.gimbal.describe())
        _test_frame(built, args.frame, problems)
    except (GimbalError, CameraError) as error:
        problems.append(f"{type(error).__name__}: {error}")
    finally:
        built.rig.close()
    _report_calibration(site, built, problems)
    for problem in problems:
        print(f"PROBLEM: {problem}")
    print("rig check: " + ("all well" if not problems else f"{len(problems)} problem(s)"))
    return 1 if problems else 0


def _report(what: str, details: dict) -> None:
    print(f"{what}: " + ", ".join(f"{key}={value}" for key, value in details.items()))


def _test_frame(built, save_to: Path | None, problems: list[str]) -> None:
    _report("camera", built.rig.camera.describe())
    frame = built.rig.frame()
    height, width = frame.shape[:2]
    print(f"test frame: {width}×{height}, mean brightness {frame.mean():.0f}/255")
    if frame.mean() < 5 or frame.mean() > 250:
        problems.append("the test frame is almost all black or all white: check the lens cap, exposure and light")
    if save_to:
        from rig.files import atomic_write_image
        atomic_write_image(save_to, frame)
        print(f"test frame saved to {save_to}")


def _report_calibration(site, built, problems: list[str]) -> None:
    if built.calibration is None:
        problems.append(f"no calibration: run `selfcam calibrate --site {site.path}` and set "
                        "[site] calibration in the site config")
        return
    cal = built.calibration
    print(f"calibration: {cal.id} ({site.calibration_path or 'ideal pinhole of the simulated camera'}), "
          f"{cal.image_size[0]}×{cal.image_size[1]}, fx={cal.K[0, 0]:.1f}, fy={cal.K[1, 1]:.1f}"
          + (f", RMS {cal.rms:.3f} px" if cal.rms is not None else ""))
    try:
        cal.check_resolution(*built.rig.camera.resolution)
    except BadInput as error:
        problems.extend(str(p) for p in error.problems)
