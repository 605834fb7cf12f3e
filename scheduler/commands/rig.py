"""`selfcam rig check`: the first command after wiring a rig."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rig.cameras import CameraError
from rig.gimbals.base import GimbalError
from rig.lights import LightsError
from scheduler.locks import RIG_LOCK, Busy, exclusive
from scheduler.rigs import BuiltRig, build_rig, lamp_only
from scheduler.roster import Roster
from scheduler.runner import state_dir
from scheduler.site import Site, load_site
from validation.problems import BadInput, Problem
from validation.toml import KeyLines

NAME = "rig"
HELP = """Talk to the rig a site config describes.

  check   connect to the camera and the gimbal; print the firmware and its
          version, the position and state, a test frame's size and the
          calibration in use; on GRBL, read $$ and compare its steps, travel,
          soft limits and homing with the site's. Every problem is printed as
          a line of the site file (file:line: [table] key = value: what is
          wrong and the fix). Exit code 0: all well; 1: the rig has problems;
          2: the site config (or the port it names) is wrong

  lights  switch the lamp of the site's [lights] table on or off by hand
          (to check its wiring); refused while a night holds the rig

examples:
  selfcam rig check --site configs/site.toml
  selfcam rig check --site configs/site.toml --frame /tmp/test-frame.png
  selfcam rig lights on --site configs/site.toml"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = actions.add_parser("check", help="connect and report on camera, gimbal and calibration")
    check.add_argument("--site", type=Path, help="site config (default: as for `night`)")
    check.add_argument("--frame", type=Path, help="also save the test frame here")
    lights = actions.add_parser("lights", help="switch the lamp on or off by hand")
    lights.add_argument("state", choices=("on", "off"))
    lights.add_argument("--site", type=Path, help="site config (default: as for `night`)")


def run(args: argparse.Namespace) -> int:
    return switch_lights(args) if args.action == "lights" else check(args)


def switch_lights(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    if site.lights.switch == "none":
        raise BadInput(
            [
                Problem(
                    str(site.path),
                    'selfcam does not switch this site\'s lamp; set switch = "gimbal" or "relay"',
                    item="lights",
                    key="switch",
                    value="none",
                )
            ]
        )
    try:
        with exclusive(state_dir(site) / RIG_LOCK, f"selfcam rig lights {args.state}"), lamp_only(site) as lamp:
            lamp.switch(args.state == "on")
    except Busy as error:
        print(f"error: the rig is busy: {error}", file=sys.stderr)
        return 1
    except (GimbalError, LightsError) as error:
        print(f"error: the lamp could not be switched {args.state}: {error}", file=sys.stderr)
        return 1
    print(f"lamp {args.state} ({site.lights.switch})")
    return 0


def check(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    print(
        f"site {site.name} ({site.path}), rig {site.rig_id}: gimbal {site.gimbal.backend}, camera {site.camera.backend}"
    )
    at = SiteLines(site)
    problems: list[Problem] = []
    built = _connect(site, at, problems)
    if built is not None:
        try:
            _check_gimbal(built, at, problems)
            _test_frame(built, args.frame, at, problems)
        except (GimbalError, CameraError) as error:
            problems.append(at.device_fault(error))
        finally:
            built.close()
        _report_calibration(site, built, at, problems)
    for problem in problems:
        print(f"PROBLEM: {problem}")
    print("rig check: " + ("all well" if not problems else f"{len(problems)} problem(s)"))
    return 1 if problems else 0


class SiteLines:
    """Problems located in the site file: the line of the key they are about."""

    def __init__(self, site: Site):
        self.site = site
        self.lines = KeyLines(site.path.read_text(encoding="utf-8"))

    def problem(self, table: str, key: str, message: str, value: Any = None) -> Problem:
        return Problem(
            str(self.site.path),
            message,
            line=self.lines.key_line(table, 0, key),
            item=table,
            key=key,
            value=getattr(getattr(self.site, table), key, None) if value is None else value,
        )

    def device_fault(self, error: Exception) -> Problem:
        """A camera fault is about [camera] source; a gimbal fault about [gimbal] port."""
        table, key = ("camera", "source") if isinstance(error, CameraError) else ("gimbal", "port")
        return self.problem(table, key, f"{type(error).__name__}: {error}")


def _connect(site: Site, at: SiteLines, problems: list[Problem]) -> BuiltRig | None:
    """The rig, or None with the fault as a problem; bad input about the port
    or the camera's source is raised again, located in the site file (exit 2)."""
    try:
        return build_rig(site, Roster(site.path, ()), day=0, require_calibration=False)
    except BadInput as error:
        raise BadInput([_located(at, problem) for problem in error.problems]) from None
    except (GimbalError, CameraError, OSError) as error:
        problems.append(at.device_fault(error))
        return None


def _located(at: SiteLines, problem: Problem) -> Problem:
    """A driver's problem ("gimbal: port = ...") as a line of the site file."""
    if problem.source not in ("gimbal", "camera"):
        return problem
    key = (problem.key or "").split(".")[0] or None
    table = problem.source
    if key == "settings":
        return Problem(
            str(at.site.path),
            problem.message,
            line=at.lines.table_line("gimbal.settings"),
            item="gimbal.settings",
            key=problem.key.partition("$")[2],
            value=problem.value,
        )
    return (
        at.problem(table, key, problem.message, problem.value)
        if key
        else Problem(str(at.site.path), problem.message, line=at.lines.table_line(table), item=table)
    )


def _check_gimbal(built: BuiltRig, at: SiteLines, problems: list[Problem]) -> None:
    gimbal = built.rig.gimbal
    _report("gimbal", gimbal.describe())
    check_settings = getattr(gimbal, "check_settings", None)  # GRBL's $$; other backends have none
    if check_settings is None:
        return
    for disagreement in check_settings():
        table = "gimbal.settings" if disagreement.key == "settings" else "gimbal"
        problems.append(at.problem(table, disagreement.key, disagreement.message, disagreement.value))


def _report(what: str, details: dict) -> None:
    print(f"{what}: " + ", ".join(f"{key}={value}" for key, value in details.items()))


def _test_frame(built: BuiltRig, save_to: Path | None, at: SiteLines, problems: list[Problem]) -> None:
    _report("camera", built.rig.camera.describe())
    frame = built.rig.frame()
    height, width = frame.shape[:2]
    print(f"test frame: {width}×{height}, mean brightness {frame.mean():.0f}/255")
    if frame.mean() < 5 or frame.mean() > 250:
        problems.append(
            at.problem(
                "camera",
                "exposure",
                "the test frame is almost all black or all white: check the lens cap, exposure and light",
            )
        )
    if save_to:
        from rig.files import atomic_write_image

        atomic_write_image(save_to, frame)
        print(f"test frame saved to {save_to}")


def _report_calibration(site: Site, built: BuiltRig, at: SiteLines, problems: list[Problem]) -> None:
    if built.calibration is None:
        problems.append(
            at.problem(
                "site",
                "calibration",
                f'no calibration: run `selfcam calibrate --site {site.path}` and set calibration = "<file>.json"',
            )
        )
        return
    cal = built.calibration
    print(
        f"calibration: {cal.id} ({site.calibration_path or 'ideal pinhole of the simulated camera'}), "
        f"{cal.image_size[0]}×{cal.image_size[1]}, fx={cal.K[0, 0]:.1f}, fy={cal.K[1, 1]:.1f}"
        + (f", RMS {cal.rms:.3f} px" if cal.rms is not None else "")
    )
    try:
        cal.check_resolution(*built.rig.camera.resolution)
    except BadInput as error:
        problems.extend(error.problems)
