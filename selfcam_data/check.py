"""Checking a finished data set folder: every problem of its labels CSV and
of the files the rows name, so a set is known whole before training reads it."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from PIL import Image

from selfcam_data.labels import LabelRow, read_labels
from selfcam_data.layout import LABELS_CSV, mask_name, resolve_image
from validation.problems import Problem


def check_dataset(root: Path) -> list[Problem]:
    """Everything wrong with a data set folder: the CSV's own checks
    (selfcam_data/labels.py), then files missing or of the wrong size, masks missing
    for simulated rows, offset rows without their centred partner, and objects
    on both sides of a split."""
    csv_path = Path(root) / LABELS_CSV
    rows = read_labels(csv_path)  # raises BadInput naming every bad line
    centred = {row.image: row for row in rows if not row.centred_image}
    problems: list[Problem] = []
    for line, row in enumerate(rows, start=2):
        problems += _file_problems(csv_path, line, row)
        problems += _partner_problems(csv_path, line, row, centred)
    problems += _split_problems(csv_path, rows)
    return problems


def _file_problems(csv_path: Path, line: int, row: LabelRow) -> list[Problem]:
    wanted = [("image", row.image)]
    if row.source == "sim":
        wanted.append(("mask", mask_name(row.image)))
    found = []
    for kind, name in wanted:
        size = _image_size(resolve_image(csv_path, name))
        if size is None:
            found.append(
                Problem(str(csv_path), f"the {kind} file is missing or unreadable", line=line, key="image", value=name)
            )
        elif size != (row.width, row.height):
            found.append(
                Problem(
                    str(csv_path),
                    f"the {kind} is {size[0]}×{size[1]}, the row says {row.width}×{row.height}",
                    line=line,
                    key="image",
                    value=name,
                )
            )
    return found


def _image_size(path: Path) -> tuple[int, int] | None:
    """Width and height from the file's header, without decoding it."""
    try:
        with Image.open(path) as image:
            return image.size
    except OSError:
        return None


def _partner_problems(csv_path: Path, line: int, row: LabelRow, centred: dict[str, LabelRow]) -> list[Problem]:
    if not row.centred_image:
        return []
    partner = centred.get(row.centred_image)
    if partner is None:
        return [
            Problem(
                str(csv_path),
                "an offset image with no centred partner in this CSV (its label was "
                "measured against an image the set does not hold)",
                line=line,
                key="centred_image",
                value=row.centred_image,
            )
        ]
    clashes = [
        name for name in ("object_id", "scene_id", "subset", "zoom") if getattr(row, name) != getattr(partner, name)
    ]
    return [
        Problem(
            str(csv_path),
            f"differs from its centred partner {partner.image} ({getattr(partner, name)!r}); offset images inherit it",
            line=line,
            key=name,
            value=getattr(row, name),
        )
        for name in clashes
    ]


def _split_problems(csv_path: Path, rows: list[LabelRow]) -> list[Problem]:
    """The split is at object level: no object on two sides."""
    subsets: dict[str, set[str]] = defaultdict(set)
    for row in rows:
        subsets[row.object_id].add(row.subset)
    return [
        Problem(
            str(csv_path),
            f"object is in several subsets ({', '.join(sorted(sides))}); the split must be at object level",
            key="object_id",
            value=object_id,
        )
        for object_id, sides in sorted(subsets.items())
        if len(sides) > 1
    ]
