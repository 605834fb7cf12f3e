"""`selfcam report`: one night on one HTML page, or one plant's registered time-lapse."""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

from scheduler.report import default_report_path, gather, nights_on_record, write_report
from scheduler.site import load_site
from scheduler.timelapse import write_timelapse
from validation.problems import bad_input

NAME = "report"
HELP = """Write a single HTML page for one night (or one plant's time-lapse): a
contact sheet of its images, each plant's status, the moves it took, the
fallbacks, retries, errors and stops, and a consistency check of the night's
files. Thumbnails are embedded, so the page is one file. With --plant instead
of --night: that plant's every night aligned to one scale and place, as an
animated GIF, an MP4 and a strip of thumbnails dated by night
(docs/timelapse.md).

examples:
  selfcam report --night 2026-12-08 --site configs/site.example.toml
  selfcam report --night 2026-12-08 --captures captures --out night.html
  selfcam report --plant A1 --captures captures --out timelapse/"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--night", type=_date, help="the night, YYYY-MM-DD")
    what.add_argument("--plant", help="a plant id: its time-lapse over every night on record")
    parser.add_argument(
        "--site",
        type=Path,
        help="site config, for its captures folder and name "
        "(default: $SELFCAM_SITE, configs/site.toml, else the example)",
    )
    parser.add_argument("--captures", type=Path, help="captures folder (default: the site's output)")
    parser.add_argument(
        "--out",
        type=Path,
        help="the HTML file (default: <captures>/reports/<night>.html); with --plant, the folder "
        "for <plant>-timelapse.gif, .mp4 and -strip.png (default: <captures>/reports)",
    )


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
    if args.plant is not None:
        return _timelapse(captures, args.plant, args.out)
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


def _timelapse(captures: Path, plant_id: str, out: Path | None) -> int:
    for kind, path in write_timelapse(captures, plant_id, out).items():
        print(f"{kind}: {path}")
    return 0
