"""`selfcam night`: image every enabled plant on the roster once, now."""

from __future__ import annotations

import argparse
import datetime as dt
import signal
import statistics
import sys
import threading
from pathlib import Path

from tqdm import tqdm

from scheduler.locks import Busy
from scheduler.night import NightWatcher, PlantResult
from scheduler.notify import Notifier, settings_from_site, summary_of_outcome
from scheduler.roster import load_roster
from scheduler.runner import NightOutcome, NightRequest, run_night, sim_day, state_dir
from scheduler.site import load_site
from validation.problems import bad_input

NAME = "night"
HELP = """Visit each enabled plant on the roster: move to its stored position, centre and
frame it with the policy, and save a timestamped image, a JSON sidecar and a
manifest row under the output folder (captures/<date>/<plant>_<time>.png).

A night that was cut short (a crash, a power cut, SIGTERM, a full disk, a
camera that dropped out) is taken up where it stopped when it is run again:
the plants already imaged are not imaged twice. Run a night that finished
again to image every plant once more. SIGTERM stops after the current plant.
Exit code 0 when every plant has its image, 1 when the night stopped early or
a plant failed (the reasons are printed and in the manifest).

example:
  selfcam night --site configs/site.example.toml --day 7"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--site",
        type=Path,
        help="site config (default: $SELFCAM_SITE, configs/site.toml, else configs/site.example.toml)",
    )
    parser.add_argument("--roster", type=Path, help="roster file (default: the one the site names)")
    parser.add_argument("--out", type=Path, help="captures folder (default: the site's output)")
    parser.add_argument("--policy", help="classical, learned, or a checkpoint folder (default: the site's)")
    parser.add_argument("--day", type=int, help="simulated rig: days since planting (default: from --date)")
    parser.add_argument(
        "--date",
        type=dt.date.fromisoformat,
        help="night's date YYYY-MM-DD (default: today; simulated rig: planting date + --day)",
    )
    parser.add_argument("--max-steps", type=int, help="moves allowed per plant (default: the site's)")
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="start a new run of every plant even when the night's last run could be taken up "
        "(unfinished, or finished with plants failed)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    roster = load_roster(args.roster or site.roster_path, site.limits)
    if not roster.enabled:
        raise bad_input(roster.path, "no enabled plants: nothing to image")
    night, day = _night_and_day(site, args)
    request = NightRequest(
        site, roster, night, day, out=args.out, policy=args.policy, max_steps=args.max_steps, fresh=args.fresh
    )
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    watcher = ProgressBar(args.quiet)
    try:
        outcome = run_night(
            request,
            should_stop=stop.is_set,
            watcher=watcher,
            on_start=lambda outcome, plants: _announce(site, request, outcome, plants, watcher),
        )
    except Busy as error:
        print(f"error: the rig is busy: {error}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
        watcher.close()
    print(night_summary(outcome), flush=True)
    Notifier(settings_from_site(site), state_dir(site)).notify(summary_of_outcome(site, outcome))
    return 0 if outcome.complete else 1


def _night_and_day(site, args) -> tuple[dt.date, int]:
    planted = dt.date.fromisoformat(site.sim.planted)
    if args.date:
        night = args.date
    elif args.day is not None and site.is_simulated:
        night = planted + dt.timedelta(days=args.day)
    else:
        night = dt.datetime.now(site.timezone).date()
    day = args.day if args.day is not None else sim_day(site, night)
    if day < 0:
        raise bad_input("command line", "must be 0 or more", key="--day", value=day)
    return night, day


def _announce(site, request: NightRequest, outcome: NightOutcome, plants: list, watcher: ProgressBar) -> None:
    taken_up = (
        f"taking up run {outcome.run.id} ({len(outcome.already_done)} plants already imaged"
        + (f"; {outcome.recovery.describe()}" if outcome.recovery else "")
        + "), "
        if outcome.resumed
        else ""
    )
    print(
        f"night {request.night} on {site.name} ({site.path}): {taken_up}{len(plants)} plants to image, "
        f"policy {request.policy or site.policy.name}"
        + (f", simulated day {request.day}" if site.is_simulated else ""),
        flush=True,
    )
    watcher.open(len(plants))


class ProgressBar(NightWatcher):
    """One bar over the night's plants; the current plant's step in its postfix."""

    def __init__(self, quiet: bool):
        self.quiet, self.bar = quiet, None

    def open(self, total: int) -> None:
        self.bar = tqdm(total=total, desc="plants", unit="plant", disable=self.quiet, file=sys.stderr)

    def step(self, plant, step, action) -> None:
        if self.bar is not None:
            self.bar.set_postfix(
                plant=plant.id, step=step, dx=f"{action.dx:+.3f}", dy=f"{action.dy:+.3f}", dz=action.dz
            )

    def plant_done(self, result: PlantResult) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def night_summary(outcome: NightOutcome) -> str:
    if outcome.run is None:
        return f"night {outcome.night}: nothing to do, {outcome.skipped}"
    lines = [summary_table(outcome.results)] if outcome.results else []
    if outcome.already_done:
        lines.append(f"imaged before this run was taken up: {', '.join(outcome.already_done)}")
    if outcome.progress.stopped:
        lines.append(f"STOPPED ({outcome.progress.stopped}): {outcome.progress.message}")
    return "\n".join(lines) or f"night {outcome.night}: every plant was already imaged in run {outcome.run.id}"


def summary_table(results: list[PlantResult]) -> str:
    """Plant, status, moves, the policy's final offset, zoom and rig time; on
    the simulated rig also the truth of where the plant ended up."""
    with_truth = any(r.truth for r in results)
    header = f"{'plant':<12} {'status':<14} {'steps':>5} {'dx':>8} {'dy':>8} {'zoom':>4} {'rig s':>6}"
    header += f" {'true dx':>8} {'true dy':>8} {'framing':>7}" if with_truth else ""
    lines = [header, "-" * len(header)]
    for r in results:
        row = (
            f"{r.plant.id:<12} {r.status:<14} {r.steps:>5} {_signed(r.action and r.action.dx):>8} "
            f"{_signed(r.action and r.action.dy):>8} {str(r.pose.zoom) if r.pose else '-':>4} {r.rig_seconds:>6.1f}"
        )
        if r.truth:
            row += f" {_signed(r.truth['dx']):>8} {_signed(r.truth['dy']):>8} {r.truth['optimal_zoom']:>7}"
        lines.append(row)
        if r.fallback:
            lines.append(f"{'':<12} framed by the fallback: {r.fallback}")
        if r.error:
            lines.append(f"{'':<12} {'why' if r.image else 'error'}: {r.error}")
    converged = [r for r in results if r.converged]
    lines.append(
        f"converged {len(converged)}/{len(results)}; median steps "
        f"{statistics.median(r.steps for r in results) if results else 0}; "
        f"rig time {sum(r.rig_seconds for r in results):.1f} s"
    )
    truths = [r.truth for r in results if r.truth]
    if truths:
        lines.append(
            "against the simulator's truth: median |dx| "
            f"{statistics.median(abs(t['dx']) for t in truths):.4f}, median |dy| "
            f"{statistics.median(abs(t['dy']) for t in truths):.4f} "
            "(framing: the zoom level that frames the plant)"
        )
    return "\n".join(lines)


def _signed(value: float | None) -> str:
    return "-" if value is None else f"{value:+.4f}"
