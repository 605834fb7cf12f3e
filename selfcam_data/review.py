"""Sanitising a labels CSV (thesis 3.1.2.1): contact sheets that show every
image with its label, and a cleaned copy of the CSV without the rows a
person drops (subject missing or occluded, label misleading), with a log
of each removal. The original CSV is never edited.

Rows are named by their id: the row's number in the CSV, 1 for the first
data row (so id = line number − 1), as printed on the sheets.

On each tile: an arrow from the image centre to where the label puts the
subject, the zoom window of the optimal view ((1 − n/20) of the width and
height; docs/conventions.md, Zoom levels) centred on the subject, and for
simulated rows a cross where the simulator knows the subject is. The cleaned
copy, the log and the sheets go beside the CSV (``selfcam_data.layout.review_outputs``).
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import cv2
import numpy as np
from PIL import Image, ImageOps
from tqdm import tqdm

from rig.files import atomic_write_image, atomic_write_text
from rig.zoom import window_fraction
from selfcam_data.labels import LabelRow, format_labels, rebase
from selfcam_data.layout import resolve_image
from validation.problems import Problem, ProblemList

ARROW, WINDOW, TRUTH, TEXT, BAD = (0, 230, 255), (255, 200, 0), (255, 0, 255), (20, 20, 20), (0, 0, 200)
LOG_COLUMNS = ("id", "image", "object_id", "dx", "dy", "reason", "removed_at")
SHEET_NAME = re.compile(r"sheet_\d{3,}\.png")
ORIENTATION_TAG = 0x0112  # EXIF: 5..8 store the picture turned by a quarter


@dataclass(frozen=True)
class Layout:
    columns: int = 5
    rows: int = 4
    tile_width: int = 320
    tile_height: int = 240  # thumbnails are fitted into this box
    caption: int = 46  # pixels of text under each thumbnail
    header: int = 30

    @property
    def per_page(self) -> int:
        return self.columns * self.rows


@dataclass(frozen=True)
class Tile:
    """One row as it appears on a sheet, and what is wrong with its image."""

    id: int
    row: LabelRow
    thumbnail: np.ndarray | None
    problem: str = ""


def load_thumbnail(path: Path, box: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """A BGR thumbnail fitting ``box`` and the image's full upright size.
    Pillow decodes JPEGs at a reduced scale (fast) and raises on a truncated
    file; EXIF orientation is applied as OpenCV's imread does."""
    with Image.open(path) as image:
        width, height = image.size
        orientation = image.getexif().get(ORIENTATION_TAG, 1)
        image.draft("RGB", box)  # JPEG only: decode at the smallest scale still >= box
        image.load()
        upright = ImageOps.exif_transpose(image).convert("RGB")
    full = (height, width) if orientation in (5, 6, 7, 8) else (width, height)
    upright.thumbnail(box, Image.Resampling.LANCZOS)
    return cv2.cvtColor(np.asarray(upright), cv2.COLOR_RGB2BGR), full


def make_tile(id_: int, row: LabelRow, csv_path: Path, layout: Layout) -> Tile:
    path = resolve_image(csv_path, row.image)
    try:
        thumbnail, (width, height) = load_thumbnail(path, (layout.tile_width, layout.tile_height))
    except FileNotFoundError:
        return Tile(id_, row, None, f"image not found: {path}")
    except OSError as error:  # unreadable, unknown format, truncated
        return Tile(id_, row, None, f"unreadable image {path}: {error}")
    if (width, height) != (row.width, row.height):
        return Tile(id_, row, thumbnail, f"the CSV says {row.width}×{row.height}, the image is {width}×{height}")
    return Tile(id_, row, thumbnail)


def draw_label(thumbnail: np.ndarray, row: LabelRow) -> np.ndarray:
    """The thumbnail with the label's arrow, zoom window and (sim) true point."""
    image = thumbnail.copy()
    scale = image.shape[1] / row.width
    centre = np.array([row.width / 2.0, row.height / 2.0])
    subject = centre + (row.x_px, -row.y_px)

    def at(point: np.ndarray) -> tuple[int, int]:  # edge-based full-size -> thumbnail pixel
        return tuple(int(round(v)) for v in point * scale - 0.5)

    half = np.array([row.width, row.height]) * window_fraction(row.zoom) / 2.0
    cv2.rectangle(image, at(subject - half), at(subject + half), WINDOW, 1, cv2.LINE_AA)
    if np.hypot(*(subject - centre)) * scale >= 3:
        cv2.arrowedLine(image, at(centre), at(subject), (0, 0, 0), 3, cv2.LINE_AA, tipLength=0.15)
        cv2.arrowedLine(image, at(centre), at(subject), ARROW, 1, cv2.LINE_AA, tipLength=0.15)
    else:
        cv2.circle(image, at(centre), 4, ARROW, 1, cv2.LINE_AA)
    if row.true_dx is not None and row.true_dy is not None:
        truth = centre * (1.0 + row.true_dx, 1.0 - row.true_dy)
        cv2.drawMarker(image, at(truth), TRUTH, cv2.MARKER_CROSS, 12, 1, cv2.LINE_AA)
    return image


def _caption(tile: Tile) -> list[str]:
    row = tile.row
    fit = (
        f"inliers {row.inliers}/{row.matches}"
        if row.inliers is not None
        else ("centred" if not row.centred_image else "")
    )
    lines = [f"#{tile.id}  {Path(row.image).name}"[:46], f"dx {row.dx:+.3f} dy {row.dy:+.3f} z{row.zoom} {fit}"]
    return lines + ([tile.problem[:46]] if tile.problem else [])


def render_tile(tile: Tile, layout: Layout) -> np.ndarray:
    box = np.full((layout.tile_height + layout.caption, layout.tile_width, 3), 255, np.uint8)
    if tile.thumbnail is not None:
        picture = draw_label(tile.thumbnail, tile.row)
        h, w = picture.shape[:2]
        y0, x0 = (layout.tile_height - h) // 2, (layout.tile_width - w) // 2
        box[y0 : y0 + h, x0 : x0 + w] = picture
    else:
        cv2.rectangle(box, (0, 0), (layout.tile_width - 1, layout.tile_height - 1), (200, 200, 200), -1)
    if tile.problem:
        cv2.rectangle(box, (0, 0), (layout.tile_width - 1, layout.tile_height + layout.caption - 1), BAD, 3)
    for index, line in enumerate(_caption(tile)):
        colour = BAD if index == 2 else TEXT
        cv2.putText(
            box, line, (4, layout.tile_height + 13 + 14 * index), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA
        )
    return box


def render_page(tiles: list[Tile], title: str, layout: Layout) -> np.ndarray:
    cell_w, cell_h = layout.tile_width + 8, layout.tile_height + layout.caption + 8
    used_rows = -(-len(tiles) // layout.columns)  # a short last page is short
    page = np.full((layout.header + used_rows * cell_h, layout.columns * cell_w, 3), 235, np.uint8)
    cv2.putText(page, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, TEXT, 1, cv2.LINE_AA)
    for index, tile in enumerate(tiles):
        y = layout.header + (index // layout.columns) * cell_h + 4
        x = (index % layout.columns) * cell_w + 4
        page[y : y + cell_h - 8, x : x + cell_w - 8] = render_tile(tile, layout)
    return page


def contact_sheets(
    rows: list[LabelRow], csv_path: Path, out_dir: Path, layout: Layout = Layout(), progress: bool = True
) -> tuple[list[Path], list[Tile]]:
    """Write ``sheet_001.png``… into ``out_dir`` (stale pages of an earlier,
    longer run are removed); returns the pages and the tiles with a problem."""
    out_dir.mkdir(parents=True, exist_ok=True)
    pages, troubled = [], []
    count = (len(rows) + layout.per_page - 1) // layout.per_page
    bar = tqdm(total=len(rows), desc="contact sheets", unit="image", disable=not progress)
    for page_index in range(count):
        first = page_index * layout.per_page
        tiles = [
            make_tile(first + i + 1, row, csv_path, layout)
            for i, row in enumerate(rows[first : first + layout.per_page])
        ]
        troubled += [tile for tile in tiles if tile.problem]
        title = (
            f"{csv_path.name}: rows {first + 1}-{first + len(tiles)} of {len(rows)}, "
            f"page {page_index + 1}/{count}   arrow: label   box: zoom window   cross: truth"
        )
        path = out_dir / f"sheet_{page_index + 1:03d}.png"
        atomic_write_image(path, render_page(tiles, title, layout))
        pages.append(path)
        bar.update(len(tiles))
    bar.close()
    _remove_stale_pages(out_dir, keep=set(pages))
    return pages, troubled


def _remove_stale_pages(out_dir: Path, keep: set[Path]) -> None:
    for path in out_dir.iterdir():
        if SHEET_NAME.fullmatch(path.name) and path not in keep:
            path.unlink()


# -- choosing rows to drop ----------------------------------------------------------------


def parse_ids(text: str, last_id: int) -> list[int]:
    """Ids from text like ``3 7 12-15`` or ``3,7,12-15``; ValueError names the bad part."""
    ids = []
    for token in re.split(r"[\s,]+", text.strip()):
        if not token:
            continue
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", token)
        if not match:
            raise ValueError(f"{token!r} is not an id or a range like 12-15")
        low, high = int(match[1]), int(match[2] or match[1])
        if not 1 <= low <= high <= last_id:
            raise ValueError(f"{token!r}: ids run from 1 to {last_id}")
        ids.extend(range(low, high + 1))
    return ids


def parse_drop_line(line: str, last_id: int, default_reason: str) -> dict[int, str]:
    """``ids[: reason]`` -> {id: reason}."""
    ids_text, _, reason = line.partition(":")
    reason = reason.strip() or default_reason
    return {id_: reason for id_ in parse_ids(ids_text, last_id)}


PROMPT_HELP = (
    "Type the ids of rows to drop, e.g. `3 7 12-15` or `3 7: subject occluded`; "
    "an empty line or `done` finishes, `quit` leaves without writing anything."
)


class Quit(Exception):
    """The person at the prompt chose to leave without writing anything."""


def prompt_drops(
    lines: Iterable[str], out: TextIO, last_id: int, interactive: bool, default_reason: str = "dropped at the prompt"
) -> dict[int, str]:
    """Drops read line by line. Interactive: a bad line is explained and the
    prompt goes on. Piped (not a terminal): every bad line is reported at
    once as bad input, naming its line, and nothing is dropped."""
    drops: dict[int, str] = {}
    problems = ProblemList("stdin")
    if interactive:
        print(PROMPT_HELP, file=out)
    for number, line in enumerate(_prompted(lines, out, interactive), start=1):
        command = line.strip()
        if command.lower() in ("", "done"):
            if interactive:
                break
            continue
        if command.lower() == "quit":
            raise Quit()
        try:
            drops.update(parse_drop_line(command, last_id, default_reason))
        except ValueError as error:
            if not interactive:
                problems.add(str(error), line=number, value=command)
                continue
            print(f"  {error}; try again", file=out)
            continue
        if interactive:
            print(f"  {len(drops)} row(s) marked to drop", file=out)
    problems.raise_if_any()
    return drops


def _prompted(lines: Iterable[str], out: TextIO, interactive: bool) -> Iterator[str]:
    iterator = iter(lines)
    while True:
        if interactive:
            print("drop> ", end="", file=out, flush=True)
        try:
            yield next(iterator)
        except StopIteration:
            return


# -- the cleaned copy -----------------------------------------------------------------------


@dataclass(frozen=True)
class Cleaned:
    kept: list[LabelRow]
    removed: list[tuple[int, LabelRow, str]]  # (id, row, reason)


def clean(rows: list[LabelRow], drops: dict[int, str]) -> Cleaned:
    kept = [row for id_, row in enumerate(rows, start=1) if id_ not in drops]
    removed = [(id_, rows[id_ - 1], reason) for id_, reason in sorted(drops.items())]
    return Cleaned(kept, removed)


def removal_log(cleaned: Cleaned, when: dt.datetime) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(LOG_COLUMNS)
    stamp = when.isoformat(timespec="seconds")
    for id_, row, reason in cleaned.removed:
        writer.writerow([id_, row.image, row.object_id, f"{row.dx:.6f}", f"{row.dy:.6f}", reason, stamp])
    return buffer.getvalue()


def check_outputs(csv_path: Path, outputs: dict[str, Path]) -> None:
    """The original is never written over, and no two outputs are one file."""
    problems = ProblemList("command line")
    original = csv_path.resolve()
    seen: dict[Path, str] = {}
    for option, path in outputs.items():
        resolved = path.resolve()
        if resolved == original:
            problems.add(
                "would overwrite the labels CSV under review; the original is never edited", key=option, value=str(path)
            )
        elif resolved in seen:
            problems.add(f"is the same file as {seen[resolved]}", key=option, value=str(path))
        seen[resolved] = option
    problems.raise_if_any()


def write_cleaned(cleaned: Cleaned, csv_path: Path, out_csv: Path, log_path: Path, when: dt.datetime) -> None:
    """The cleaned CSV (image paths rebased if it lives in another folder) and
    the removal log, each written atomically (log last: a log never names
    removals that are not in effect)."""
    atomic_write_text(out_csv, format_labels(rebase(cleaned.kept, csv_path, out_csv)))
    atomic_write_text(log_path, removal_log(cleaned, when))


def image_problems(troubled: list[Tile], drops: dict[int, str]) -> list[Problem]:
    """Rows with a broken image that were not dropped: the cleaned CSV still has them."""
    return [
        Problem(tile.row.image, f"row {tile.id}: {tile.problem}; drop it (id {tile.id}) or fix the file")
        for tile in troubled
        if tile.id not in drops
    ]
