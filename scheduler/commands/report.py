"""`selfcam report`: one night on one HTML page."""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

from scheduler.report import default_report_path, gather, nights_on_record, write_report
from scheduler.site import load_site
from validation.problems import bad_input

NAME = "report"
HELP = """Write a single HTML page for one night: a contact sheet of its images, each
plant's status, the moves it took, the fallbacks, retries, errors and stops,
and a consistency check of the night's files. Thumbnails are embedded, so the
page is one file.

examples:
  selfcam report --night 2026-12-08 --site configs/site.example.toml
  selfcam report --night 2026-12-08 --captures captures --out night.html"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--night", required=True, type=_date, help="the night, YYYY-MM-DD")
    parser.add_argument(
        "--site",
        type=Path,
        help="site config, for its captures folder and name "
        "(default: $SELFCAM_SITE, configs/site.toml, else the example)",
    )
    parser.add_argument("--captures", type=Path, help="captures folder (default: the site's output)")
    parser.add_argument("--out", type=Path, help="the HTML file (default: <captures>/reports/<night>.html)")


def _date(text: str) -> dt.date:
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a date written YYYY-MM-DD") from None


def run(args: argparse.Namespace) -> int:
    site = None if args.captures else load_site(args.site)
    captures = args.captures or site.output
    if not captures.is_dir():
        raise bad_input(captures, "no such captures folder", key="--captures")
    record = gather(captures, args.night)
    if not record.rows and not record.events:
        nights = nights_on_record(captures)
        raise bad_input(
            captures,
            f"nothing recorded for this night; nights on record: {', '.join(nights[-10:]) or 'none'}",
            key="--night",
            value=args.night.isoformat(),
        )
    out = write_report(record, args.out or default_report_path(record.captures, args.night), site.name if site else "")
    images = sum(1 for row in record.rows if row.get("image"))
    print(
        f"{out}: {images} images, {len(record.rows) - images} failed attempts, "
        f"{'consistent' if not record.audit else f'{len(record.audit)} consistency problems'}"
    )
    return 0 if not record.audit else 1
