"""`selfcam night`: image every enabled plant on the roster once, now."""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import sys
from pathlib import Path

from tqdm import tqdm

from rig.problems import bad_input
from scheduler.captures import CaptureStore
from scheduler.night import LoopSettings, NightContext, PlantResult, image_plant
from scheduler.rigs import build_rig, sim_start_time
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_jax.action import DeadBands
from selfcam_jax.classical import ClassicalPolicy
from selfcam_jax.policy import load_policy

NAME = "night"
HELP = """Visit each enabled plant on the roster: move to its stored position, centre and
frame it with the policy, and save a timestamped image, a JSON sidecar and a
manifest row under the output folder (captures/<date>/<plant>_<time>.png).

example:
  selfcam night --site configs/site.example.toml --day 7"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--site", type=Path, help="site config (default: $SELFCAM_SITE, configs/site.toml, "
                                                  "else configs/site.example.toml)")
    parser.add_argument("--roster", type=Path, help="roster file (default: the one the site names)")
    parser.add_argument("--out", type=Path, help="captures folder (default: the site's output)")
    parser.add_argument("--policy", help="classical, learned, or a checkpoint folder (default: the site's)")
    parser.add_argument("--day", type=int, help="simulated rig: days since planting (default: from --date)")
    parser.add_argument("--date", type=dt.date.fromisoformat,
                        help="night's date YYYY-MM-DD (default: today; simulated rig: planting date + --day)")
    parser.add_argument("--max-steps", type=int, help="moves allowed per plant (default: the site's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    roster = load_roster(args.roster or site.roster_path, site.limits)
    if not roster.enabled:
        raise bad_input(roster.path, "no enabled plants: nothing to image")
    night, day = _night_and_day(site, args)
    policy = _policy(site, args.policy)
    built = build_rig(site, roster, day)
    store = CaptureStore(args.out or site.output)
    settings = LoopSettings(max_steps=args.max_steps or site["policy"]["max_steps"],
                            conversion=site["policy"]["conversion"])
    start = sim_start_time(site, night) if built.simulated else dt.datetime.now(site.timezone)
    zero = built.rig.clock.now()
    ctx = NightContext(built.rig, built.calibration, policy, store, night,
                       clock_to_time=lambda t: start + dt.timedelta(seconds=t - zero), settings=settings,
                       rig_id=site.rig_id, extra_sidecar={"day": day} if built.simulated else {})
    truth = _truth(built) if built.simulated else None
    print(f"night {night} on {site.name} ({site.path}): {len(roster.enabled)} plants, policy {policy.name}, "
          f"captures in {store.root}" + (f", simulated day {day}" if built.simulated else ""))
    try:
        results = [_image_with_progress(ctx, plant, truth, args.quiet) for plant in roster.enabled]
    finally:
        built.rig.close()
    print(summary_table(results))
    return 0


def _night_and_day(site, args) -> tuple[dt.date, int]:
    planted = dt.date.fromisoformat(site["sim"]["planted"])
    if args.date:
        night = args.date
    elif args.day is not None and site.is_simulated:
        night = planted + dt.timedelta(days=args.day)
    else:
        night = dt.datetime.now(site.timezone).date()
    day = args.day if args.day is not None else max(0, (night - planted).days)
    if day < 0:
        raise bad_input("command line", "must be 0 or more", key="--day", value=day)
    return night, day


def _policy(site, requested: str | None):
    name = requested or site["policy"]["name"]
    if name == "classical":
        bands = DeadBands(x=float(site["policy"]["deadband_x"]), y=float(site["policy"]["deadband_y"]), zoom=1)
        return ClassicalPolicy(bands=bands)
    try:
        return load_policy(None if name == "learned" else name)
    except (FileNotFoundError, ModuleNotFoundError) as error:
        raise bad_input("policy", f"cannot load {name!r}: {error}; use --policy classical") from None


def _truth(built):
    camera = built.rig.camera

    def truth(plant_id: str) -> dict:
        t = camera.truth(plant_id)
        return {"dx": t.dx, "dy": t.dy, "optimal_zoom": t.optimal_zoom, "zoom": camera.zoom.level,
                "in_view": t.in_view}
    return truth


def _image_with_progress(ctx: NightContext, plant, truth, quiet: bool) -> PlantResult:
    with tqdm(total=ctx.settings.max_steps + 1, desc=f"{plant.id:>10}", unit="step", leave=False,
              disable=quiet, file=sys.stderr) as bar:
        def on_step(step, action):
            bar.update(1)
            bar.set_postfix(dx=f"{action.dx:+.3f}", dy=f"{action.dy:+.3f}", dz=action.dz)
        return image_plant(ctx, plant, truth, on_step)


def summary_table(results: list[PlantResult]) -> str:
    header = f"{'plant':<12} {'status':<14} {'steps':>5} {'dx':>8} {'dy':>8} {'zoom':>4} {'rig s':>6}"
    lines = [header, "-" * len(header)]
    for r in results:
        dx = f"{r.action.dx:+.4f}" if r.action else "-"
        dy = f"{r.action.dy:+.4f}" if r.action else "-"
        zoom = str(r.pose.zoom) if r.pose else "-"
        lines.append(f"{r.plant.id:<12} {r.status:<14} {r.steps:>5} {dx:>8} {dy:>8} {zoom:>4} {r.rig_seconds:>6.1f}")
        if r.error:
            lines.append(f"{'':<12} error: {r.error}")
    converged = [r for r in results if r.converged]
    lines.append(f"converged {len(converged)}/{len(results)}; median steps "
                 f"{statistics.median(r.steps for r in results) if results else 0}; "
                 f"rig time {sum(r.rig_seconds for r in results):.1f} s")
    truths = [r.truth for r in results if r.truth]
    if truths:
        lines.append("against the simulator's truth: median |dx| "
                     f"{statistics.median(abs(t['dx']) for t in truths):.4f}, median |dy| "
                     f"{statistics.median(abs(t['dy']) for t in truths):.4f}")
    return "\n".join(lines)
