"""`selfcam schedule`: the nightly service, or its status."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scheduler.locks import Busy
from scheduler.service import format_status, serve, service_status
from scheduler.site import load_site

NAME = "schedule"
HELP = """Run the nightly service: image the roster every night at the time the site's
[schedule] gives (hour, minute, day_of_week, in the site's timezone), until
stopped with SIGTERM or Ctrl-C. The job is kept in a SQLite job store in the
site's state folder (default <output>/.selfcam), so a restart neither loses
nor duplicates it; a night missed while the service was down is run once on
start if it is still within misfire_grace_hours; a night cut short is taken
up where it stopped. Log: <state>/selfcam.log (rotated). Run it under systemd
(docs/service.md).

examples:
  selfcam schedule --site configs/site.toml
  selfcam schedule --site configs/site.toml --status"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--site",
        type=Path,
        help="site config (default: $SELFCAM_SITE, configs/site.toml, else configs/site.example.toml)",
    )
    parser.add_argument(
        "--status",
        action="store_true",
        help="print the next run, whether the service is running, and the last night; then exit",
    )
    parser.add_argument("--json", action="store_true", help="with --status: print it as JSON")


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    if args.status:
        status = service_status(site)
        print(json.dumps(status.as_dict(), indent=2) if args.json else format_status(status))
        return 0
    try:
        return serve(site)
    except Busy as error:
        print(f"error: another scheduler serves this site: {error}", file=sys.stderr)
        return 1
