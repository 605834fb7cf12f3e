"""`selfcam review`: contact sheets of a labels CSV and a cleaned copy without
the rows a person drops (thesis 3.1.2.1)."""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from pathlib import Path

from selfcam_data import review
from selfcam_data.labels import LabelRow, read_labels
from selfcam_data.layout import review_outputs
from validation.problems import BadInput, Problem

NAME = "review"
HELP = """Draw contact sheets (PNG pages: each image with its label as an arrow from the
centre and its zoom window), then drop rows by id, on the command line or at a
prompt, and write a cleaned copy of the CSV and a log of the removals. The
original CSV is never edited. Ids are row numbers (1 = first data row), as
printed on the sheets. Without --drop, ids are read at a prompt (from stdin
when it is not a terminal: one `ids[: reason]` per line).

examples:
  selfcam review labels.csv                       # sheets in labels_review/, then the prompt
  selfcam review labels.csv --drop 3 7 12-15 --reason "subject occluded" --no-sheets
  echo "4 9: label misleading" | selfcam review labels.csv --out clean.csv"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("labels", type=Path, help="labels CSV to review")
    parser.add_argument(
        "--drop", nargs="+", default=[], metavar="IDS", help="ids or ranges to drop, e.g. 3 7 12-15 (no prompt then)"
    )
    parser.add_argument("--reason", default="dropped on the command line", help="logged for --drop")
    parser.add_argument("--out", type=Path, help="cleaned CSV (default: <labels>.clean.csv)")
    parser.add_argument("--log", type=Path, help="log of removals (default: <labels>.removed.csv)")
    parser.add_argument("--sheets", type=Path, help="folder for the pages (default: <labels>_review/)")
    sheets = parser.add_mutually_exclusive_group()
    sheets.add_argument("--no-sheets", action="store_true", help="do not draw the contact sheets")
    sheets.add_argument("--sheets-only", action="store_true", help="draw the sheets, write nothing else")
    parser.add_argument(
        "--per-page", type=int, default=20, choices=[4, 6, 9, 12, 16, 20, 25, 30], help="images per page (default: 20)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    rows = read_labels(args.labels)
    out_csv, log_path, sheets_dir = review_outputs(args.labels)
    outputs = {"--out": args.out or out_csv, "--log": args.log or log_path}
    review.check_outputs(args.labels, outputs)
    drops = _command_line_drops(args, len(rows))
    troubled = _draw(args, rows, args.sheets or sheets_dir)
    if args.sheets_only:
        return _finish(review.image_problems(troubled, {}))
    if not args.drop:
        drops = _prompt(len(rows))
        if drops is None:
            print("left without writing anything", file=sys.stderr)
            return 1
    cleaned = review.clean(rows, drops)
    review.write_cleaned(cleaned, args.labels, outputs["--out"], outputs["--log"], dt.datetime.now().astimezone())
    print(
        f"{outputs['--out']}: {len(cleaned.kept)} of {len(rows)} rows kept; "
        f"{len(cleaned.removed)} removal(s) logged in {outputs['--log']}"
    )
    return _finish(review.image_problems(troubled, drops))


def _command_line_drops(args: argparse.Namespace, last_id: int) -> dict[int, str]:
    try:
        return review.parse_drop_line(" ".join(args.drop), last_id, args.reason) if args.drop else {}
    except ValueError as error:
        raise BadInput([Problem("command line", str(error), key="--drop", value=" ".join(args.drop))]) from None


def _draw(args: argparse.Namespace, rows: list[LabelRow], sheets_dir: Path) -> list[review.Tile]:
    if args.no_sheets:
        return []
    columns = {4: 2, 6: 3, 9: 3, 12: 4, 16: 4, 20: 5, 25: 5, 30: 6}[args.per_page]
    layout = review.Layout(columns=columns, rows=args.per_page // columns)
    pages, troubled = review.contact_sheets(rows, args.labels, sheets_dir, layout, progress=not args.no_progress)
    print(f"{len(pages)} contact sheet(s) in {sheets_dir}/")
    return troubled


def _prompt(last_id: int) -> dict[int, str] | None:
    interactive = sys.stdin.isatty()
    try:
        return review.prompt_drops(sys.stdin, sys.stdout, last_id, interactive)
    except review.Quit:
        return None


def _finish(problems: list[Problem]) -> int:
    if problems:
        raise BadInput(problems)
    return 0
