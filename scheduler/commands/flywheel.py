"""`selfcam flywheel`: fine-tune the model in use on the rig's own labelled pairs."""

from __future__ import annotations

import argparse
import datetime as dt
import signal
import sys
from pathlib import Path

from scheduler.locks import Busy
from scheduler.site import load_site
from validation.problems import bad_input

NAME = "flywheel"
HELP = """Fine-tune the learned policy in use on the rig's own pairs (docs/flywheel.md):
every night's <captures>/pairs/<night>/labels.csv, mixed with a share of
simulated images ([flywheel] replay_share). A fixed share of the plants, and
the latest night of the others, never train: the old and the new model are
scored on both (model / X / Y accuracy, as `selfcam eval` scores the policy),
and the new model becomes the one the nights use only when it is better on
both. Every model is kept in <state>/models/ (registry.json), so --rollback
can bring the previous one back.

The fine-tune runs for [flywheel] budget_minutes, and stops
[flywheel] margin_minutes before --until. SIGTERM (or Ctrl-C) stops it
cleanly: the model in use and the registry are untouched, nothing
half-written is left, and the exit code is 3. It holds the rig lock while
it fine-tunes, as a night does: while a night drives the rig it does not
start (exit 1).

examples:
  selfcam flywheel --site configs/site.toml
  selfcam flywheel --site configs/site.toml --budget-minutes 10 --until 2026-12-18T21:30
  selfcam flywheel --site configs/site.toml --status
  selfcam flywheel --site configs/site.toml --rollback"""

EXIT_STOPPED = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--site", type=Path, help="site config (default: $SELFCAM_SITE, configs/site.toml, else the example)"
    )
    parser.add_argument(
        "--budget-minutes", type=float, help="the fine-tune's time budget (default: [flywheel] budget_minutes)"
    )
    parser.add_argument(
        "--until",
        metavar="ISO-DATETIME",
        help="when the next night starts, e.g. 2026-12-18T22:00 (the site's timezone unless it has an offset)",
    )
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--rollback", action="store_true", help="make the previous promoted model current again")
    what.add_argument("--status", action="store_true", help="print the registry and each model's numbers")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def parse_until(text: str | None) -> dt.datetime | None:
    if text is None:
        return None
    try:
        return dt.datetime.fromisoformat(text)
    except ValueError:
        raise bad_input(
            "command line",
            "must be an ISO 8601 date and time, e.g. 2026-12-18T22:00 or 2026-12-18T22:00+00:00",
            key="--until",
            value=text,
        ) from None


def run(args: argparse.Namespace) -> int:
    from scheduler import flywheel

    site = load_site(args.site)
    until = parse_until(args.until)
    if args.budget_minutes is not None and args.budget_minutes <= 0:
        raise bad_input("command line", "must be greater than 0", key="--budget-minutes", value=args.budget_minutes)
    if args.status:
        print(flywheel.describe_registry(site))
        return 0
    if args.rollback:
        current = flywheel.rollback(site)
        print(f"rolled back: the model in use is {current or 'the shipped model'}")
        return 0
    stop = _stop_on_signals()
    try:
        outcome = flywheel.run_flywheel(
            site, until=until, should_stop=stop, progress=not args.quiet, budget_minutes=args.budget_minutes
        )
    except Busy as error:
        print(f"error: the rig or the registry is busy: {error}", file=sys.stderr)
        return 1
    print(outcome.describe())
    return EXIT_STOPPED if outcome.stopped else 0


def _stop_on_signals():
    """A should_stop() that turns true on SIGTERM or SIGINT."""
    asked: list[int] = []

    def note(signum: int, _frame) -> None:
        asked.append(signum)
        print(f"flywheel: {signal.Signals(signum).name}: stopping", file=sys.stderr, flush=True)

    signal.signal(signal.SIGTERM, note)
    signal.signal(signal.SIGINT, note)
    return lambda: bool(asked)
