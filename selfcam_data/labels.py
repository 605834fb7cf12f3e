"""The labels CSV (docs/conventions.md, Labels CSV): one row per image, the one
place its columns are defined, read (every problem named by file, line, column
and value) and written (atomically: a crash never leaves half a file).

Image paths are stored as written; a relative path is relative to the folder
the CSV is in (``selfcam_data.layout.resolve_image``), so a data set folder
can be moved whole.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from rig.files import atomic_write_text
from rig.zoom import Z_MAX
from selfcam_data.layout import moved_name
from validation.problems import ProblemList, bad_input
from validation.toml import Field, at_least, in_range, matches, one_of, optional

SUBSETS = ("train", "val", "test")
SOURCES = ("rig", "phone", "sim")
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")

# The columns in file order. The first group is required; the last five may be
# missing from a file's header (they are then blank for every row).
REQUIRED_COLUMNS = (
    "image",
    "object_id",
    "scene_id",
    "subset",
    "is_plant",
    "x_px",
    "y_px",
    "dx",
    "dy",
    "zoom",
    "width",
    "height",
    "source",
)
OPTIONAL_COLUMNS = ("true_dx", "true_dy", "centred_image", "matches", "inliers")
COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS

# dx is x_px / (W/2) as written with 6 decimals; rows that disagree by more
# than this were edited by hand or computed wrongly.
NORMALISATION_TOLERANCE = 1e-4


@dataclass(frozen=True)
class LabelRow:
    """One labelled image. ``x_px, y_px`` are where the subject is, in pixels
    from the image centre (right and up positive); ``dx, dy`` the same
    normalised by half the image's width and height (thesis eq. 3.1)."""

    image: str
    object_id: str
    scene_id: str
    subset: str
    is_plant: bool
    x_px: float
    y_px: float
    dx: float
    dy: float
    zoom: int  # zoom level of the optimal view, 0..Z_MAX
    width: int
    height: int
    source: str  # rig, phone or sim
    true_dx: float | None = None  # simulated images only: what the simulator knows
    true_dy: float | None = None
    centred_image: str = ""  # the centred partner an offset label was measured against
    matches: int | None = None  # feature matches and homography inliers behind the label
    inliers: int | None = None

    @classmethod
    def from_pixels(cls, *, x_px: float, y_px: float, width: int, height: int, **other: Any) -> LabelRow:
        """A row whose dx, dy are computed from the pixel offset (eq. 3.1)."""
        return cls(
            x_px=x_px, y_px=y_px, dx=x_px / (0.5 * width), dy=y_px / (0.5 * height), width=width, height=height, **other
        )

    def problems(self) -> list[tuple[str, Any, str]]:
        """(column, value, what is allowed) for everything wrong with this row."""
        found = []
        for name in COLUMNS:
            value = getattr(self, name)
            message = _COLUMN_RULES[name].check(value)
            if message:
                found.append((name, value, message))
        return found or _row_problems(self)


@dataclass(frozen=True)
class _Rule:
    """How one column is parsed from text, checked (``validation``'s Field:
    its type and what is allowed) and written back."""

    parse: Callable[[str], Any]
    field: Field
    format: Callable[[Any], str]

    def check(self, value: Any) -> str:
        """ "" when the value is allowed, else what is allowed."""
        return self.field.problem(value) or ""


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError
    return value


def _parse_bool(text: str) -> bool:
    if text not in ("0", "1"):
        raise ValueError
    return text == "1"


def _optional(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    return lambda text: None if text == "" else parse(text)


def _path_text(value: str) -> str | None:
    return None if value.strip() == value and value else "must be a non-empty path without leading or trailing spaces"


def _optional_path(value: str) -> str | None:
    return None if value == "" else _path_text(value)


def _fixed(decimals: int) -> Callable[[Any], str]:
    return lambda value: "" if value is None else f"{value:.{decimals}f}"


def _text(value: Any) -> str:
    return "" if value is None else str(value)


_NUMBER, _WHOLE, _BLANK = (int, float), (int,), (type(None),)
_ID = Field((str,), check=matches(ID_PATTERN, "letters, digits, '.', '_' or '-', starting with a letter or digit"))
_PX = _Rule(_parse_float, Field(_NUMBER, check=in_range(-1e6, 1e6), allowed="a number"), _fixed(3))
_NORMALISED = _Rule(_parse_float, Field(_NUMBER, check=in_range(-1.0, 1.0), allowed="a number"), _fixed(6))
_TRUTH = _Rule(
    _optional(_parse_float),
    Field(_NUMBER + _BLANK, check=optional(in_range(-1.0, 1.0)), allowed="a number or blank"),
    _fixed(6),
)
_SIZE = _Rule(int, Field(_WHOLE, check=at_least(1), allowed="a whole number"), _text)
_COUNT = _Rule(
    _optional(int), Field(_WHOLE + _BLANK, check=optional(at_least(0)), allowed="a whole number or blank"), _text
)
_COLUMN_RULES: dict[str, _Rule] = {
    "image": _Rule(str, Field((str,), check=_path_text), _text),
    "object_id": _Rule(str, _ID, _text),
    "scene_id": _Rule(str, _ID, _text),
    "subset": _Rule(str, Field((str,), check=one_of(*SUBSETS)), _text),
    "is_plant": _Rule(_parse_bool, Field((bool,), allowed="0 or 1"), lambda v: "1" if v else "0"),
    "x_px": _PX,
    "y_px": _PX,
    "dx": _NORMALISED,
    "dy": _NORMALISED,
    "zoom": _Rule(int, Field(_WHOLE, check=in_range(0, Z_MAX), allowed="a whole number"), _text),
    "width": _SIZE,
    "height": _SIZE,
    "source": _Rule(str, Field((str,), check=one_of(*SOURCES)), _text),
    "true_dx": _TRUTH,
    "true_dy": _TRUTH,
    "centred_image": _Rule(str, Field((str,), check=_optional_path), _text),
    "matches": _COUNT,
    "inliers": _COUNT,
}
assert tuple(_COLUMN_RULES) == COLUMNS == tuple(f.name for f in fields(LabelRow))


def _row_problems(row: LabelRow) -> list[tuple[str, Any, str]]:
    """Checks between columns, once every column is valid on its own."""
    found = []
    for offset, norm, size in (("x_px", "dx", "width"), ("y_px", "dy", "height")):
        expected = getattr(row, offset) / (0.5 * getattr(row, size))
        if abs(getattr(row, norm) - expected) > NORMALISATION_TOLERANCE:
            found.append(
                (norm, getattr(row, norm), f"must equal {offset} / ({size}/2) = {expected:.6f} (thesis eq. 3.1)")
            )
    has_truth = row.true_dx is not None and row.true_dy is not None
    if row.source == "sim" and not has_truth:
        found.append(("true_dx", row.true_dx, "simulated rows must carry true_dx and true_dy"))
    if (row.true_dx is None) != (row.true_dy is None):
        found.append(("true_dy", row.true_dy, "true_dx and true_dy are given together or not at all"))
    if row.inliers is not None and row.matches is not None and row.inliers > row.matches:
        found.append(("inliers", row.inliers, f"cannot exceed matches ({row.matches})"))
    return found


def rebase(rows: Iterable[LabelRow], from_csv: str | Path, to_csv: str | Path) -> list[LabelRow]:
    """The rows as a CSV in another folder must store them: relative image
    paths rewritten so that they still name the same files."""
    return [
        replace(
            row,
            image=moved_name(row.image, from_csv, to_csv),
            centred_image=moved_name(row.centred_image, from_csv, to_csv),
        )
        for row in rows
    ]


def read_labels(path: str | Path) -> list[LabelRow]:
    """Every row of a labels CSV; raises BadInput naming every bad column,
    line and value (all of them, not just the first)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise bad_input(path, "labels CSV not found") from None
    except UnicodeDecodeError as error:
        raise bad_input(path, f"is not UTF-8 text ({error.reason} at byte {error.start})") from None
    return parse_labels(text, str(path))


def parse_labels(text: str, source: str) -> list[LabelRow]:
    problems = ProblemList(source)
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None:
        raise bad_input(source, f"is empty; a labels CSV starts with the header {','.join(COLUMNS)}")
    _check_header(header, problems)
    problems.raise_if_any()
    rows: list[LabelRow] = []
    first_line_of: dict[str, int] = {}
    for line_number, cells in enumerate(reader, start=2):
        if not cells:
            continue  # a blank line, e.g. at the end of a hand-edited file
        row = _parse_row(dict(zip(header, cells)), len(cells) - len(header), line_number, problems)
        if row is None:
            continue
        if row.image in first_line_of:
            problems.add(
                f"duplicate image: already labelled on line {first_line_of[row.image]}",
                line=line_number,
                key="image",
                value=row.image,
            )
            continue
        first_line_of[row.image] = line_number
        rows.append(row)
    problems.raise_if_any()
    return rows


def _check_header(header: list[str], problems: ProblemList) -> None:
    missing = [name for name in REQUIRED_COLUMNS if name not in header]
    if missing:
        problems.add(
            f"missing column(s) {', '.join(missing)}; a labels CSV has the columns {','.join(COLUMNS)}", line=1
        )
    for name in header:
        if name not in COLUMNS:
            problems.add(f"unknown column; allowed: {', '.join(COLUMNS)}", line=1, key=name)
    duplicated = sorted({name for name in header if header.count(name) > 1})
    for name in duplicated:
        problems.add("column appears more than once", line=1, key=name)


def _parse_row(cells: dict[str, str], extra_cells: int, line: int, problems: ProblemList) -> LabelRow | None:
    """One data row, or None after reporting what is wrong with it."""
    if extra_cells != 0:
        problems.add(
            f"has {abs(extra_cells)} {'more' if extra_cells > 0 else 'fewer'} cells than the header", line=line
        )
        return None
    values, bad = {}, False
    for name in COLUMNS:
        text = cells.get(name, "")
        try:
            values[name] = _COLUMN_RULES[name].parse(text)
        except ValueError:
            values[name] = text
        message = _COLUMN_RULES[name].check(values[name])
        if message:
            problems.add(message, line=line, key=name, value=text)
            bad = True
    if bad:
        return None
    row = LabelRow(**values)
    wrong = _row_problems(row)
    for name, value, message in wrong:
        problems.add(message, line=line, key=name, value=value)
    return None if wrong else row


def format_labels(rows: Iterable[LabelRow], *, header: bool = True) -> str:
    """CSV text of ``rows``; raises ValueError on a row that breaks the schema,
    so that a bug upstream never reaches the disk."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    if header:
        writer.writerow(COLUMNS)
    for row in rows:
        wrong = row.problems()
        if wrong:
            details = "; ".join(f"{name} = {value!r}: {message}" for name, value, message in wrong)
            raise ValueError(f"label row for {row.image} breaks the schema: {details}")
        values = asdict(row)
        writer.writerow([_COLUMN_RULES[name].format(values[name]) for name in COLUMNS])
    return buffer.getvalue()


def write_labels(path: str | Path, rows: Iterable[LabelRow]) -> None:
    """Write a whole labels CSV atomically."""
    atomic_write_text(path, format_labels(rows))


def append_labels(path: str | Path, rows: Iterable[LabelRow]) -> None:
    """Add rows to a labels CSV (creating it if needed), atomically: the old
    rows are checked, the whole file is rewritten beside it and renamed over.
    An image already in the file is bad input, not a second label."""
    path = Path(path)
    existing = read_labels(path) if path.exists() else []
    rows = list(rows)
    known = {row.image for row in existing}
    problems = ProblemList(str(path))
    for row in rows:
        if row.image in known:
            problems.add(
                "is labelled twice (already in this CSV, or twice among the new rows); "
                "remove one first or write to another file",
                key="image",
                value=row.image,
            )
        known.add(row.image)
    problems.raise_if_any()
    write_labels(path, existing + rows)
