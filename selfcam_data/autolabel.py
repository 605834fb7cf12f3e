"""Auto-labelling of photographs (thesis 3.1.4.2): a folder of centred images
and a folder of offset images; each offset image is matched to its centred
image by file name and labelled by rig/offsets.py.

File names (docs/labels.md): a centred image is named ``<object>.<ext>`` or
``<object>@<scene>.<ext>`` (the same object placed in several scenes keeps
its id, so the object-level train/val split keeps it on one side); its offset
images are named after it plus ``_<anything>``: ``centred/mug01@desk.jpg``
goes with ``offset/mug01@desk_1.jpg``, ``offset/mug01@desk_left.jpg``. When
two centred names both fit (``mug`` and ``mug_01`` for ``mug_01_3.jpg``),
the longer one wins.

Nothing is dropped silently and no label is made up: every image that gets
no row is reported with the reason, and the rows that could be made are
still written.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from tqdm import tqdm

from rig.offsets import Features, OffsetSettings, detect_features, estimate_from_matches, match_features
from selfcam_data.labels import ID_PATTERN, LabelRow
from selfcam_data.layout import stored_name
from validation.problems import Problem

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


class ImageError(Exception):
    """An image file that cannot be used, and why."""


def load_image(path: Path) -> np.ndarray:
    """A BGR uint8 image, turned upright by its EXIF orientation as OpenCV does.
    Pillow reads it first only to check that it is whole: OpenCV returns a
    truncated JPEG half grey without a word."""
    try:
        with Image.open(path) as image:
            image.load()
    except FileNotFoundError:
        raise ImageError("file not found") from None
    except OSError as error:  # Pillow's UnidentifiedImageError and "truncated" are OSErrors
        raise ImageError(f"unreadable or truncated image ({error})") from None
    pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if pixels is None:
        raise ImageError("OpenCV cannot decode this image")
    return pixels


@dataclass(frozen=True)
class Plan:
    """Which offset images go with which centred image, and what cannot be paired."""

    centred: dict[str, Path]  # centred name (file name less suffix) -> centred image
    offsets: dict[str, list[Path]]  # centred name -> its offset images
    problems: list[Problem]
    ignored: list[Path]  # files that are not images (reported as a note)


def image_files(folder: Path) -> tuple[list[Path], list[Path]]:
    """(images, other files) directly in ``folder``; hidden files are skipped."""
    images, others = [], []
    for path in sorted(folder.iterdir()):
        if path.name.startswith(".") or not path.is_file():
            continue
        (images if path.suffix.lower() in IMAGE_SUFFIXES else others).append(path)
    return images, others


def plan_pairs(centred_dir: Path, offset_dir: Path) -> Plan:
    """Pair offset images with centred images by the file-name convention."""
    problems: list[Problem] = []
    centred_images, centred_other = image_files(centred_dir)
    offset_images, offset_other = image_files(offset_dir)
    centred, ambiguous = _centred_by_name(centred_images, problems)
    offsets: dict[str, list[Path]] = defaultdict(list)
    for path in _unique_offsets(offset_images, problems):
        name = _partner(path.stem, centred.keys() | ambiguous)
        if name is None:
            problems.append(Problem(str(path), _no_partner_reason(path, centred_dir)))
        elif name in ambiguous:
            problems.append(
                Problem(str(path), f"its centred partner {name!r} is ambiguous (two centred images share that name)")
            )
        else:
            offsets[name].append(path)
    return Plan(centred, dict(offsets), problems, centred_other + offset_other)


def split_name(name: str) -> tuple[str, str | None]:
    """(object id, scene id or None) of a centred name ``<object>[@<scene>]``."""
    object_id, _, scene_id = name.partition("@")
    return object_id, scene_id or None


def _centred_by_name(paths: list[Path], problems: list[Problem]) -> tuple[dict[str, Path], set[str]]:
    """Centred images by name; names taken by two files are set aside."""
    by_stem: dict[str, list[Path]] = defaultdict(list)
    for path in paths:
        by_stem[path.stem].append(path)
    centred, ambiguous = {}, set()
    for stem, same in by_stem.items():
        object_id, scene_id = split_name(stem)
        if len(same) > 1:
            ambiguous.add(stem)
            for path in same:
                problems.append(
                    Problem(
                        str(path),
                        f"duplicate name: {', '.join(p.name for p in same)} "
                        f"are both centred images of {stem!r}; keep one",
                    )
                )
        elif not ID_PATTERN.fullmatch(object_id) or (scene_id and not ID_PATTERN.fullmatch(scene_id)):
            problems.append(
                Problem(
                    str(same[0]),
                    "a centred image is named <object>.<ext> or "
                    "<object>@<scene>.<ext>, each part letters, digits, "
                    "'.', '_' or '-'; rename the file",
                )
            )
        else:
            centred[stem] = same[0]
    return centred, ambiguous


def _unique_offsets(paths: list[Path], problems: list[Problem]) -> list[Path]:
    """Offset images whose name (without suffix) no other offset image shares."""
    by_stem: dict[str, list[Path]] = defaultdict(list)
    for path in paths:
        by_stem[path.stem].append(path)
    unique = []
    for same in by_stem.values():
        if len(same) == 1:
            unique.append(same[0])
            continue
        for path in same:
            problems.append(
                Problem(
                    str(path),
                    f"duplicate name: {', '.join(p.name for p in same)} "
                    f"share one name (the same view twice?); keep one",
                )
            )
    return unique


def _partner(stem: str, names: Iterable[str]) -> str | None:
    """The longest centred name that ``stem`` starts with, followed by '_' and more."""
    fits = [name for name in names if stem.startswith(name + "_") and len(stem) > len(name) + 1]
    return max(fits, key=len) if fits else None


def _no_partner_reason(path: Path, centred_dir: Path) -> str:
    if "_" not in path.stem:
        return (
            f"no centred partner: an offset image is named <name>_<anything> after its centred "
            f"image <name>.<ext> in {centred_dir}"
        )
    guess = path.stem.rsplit("_", 1)[0]
    return f"no centred partner: expected e.g. {centred_dir / guess}.jpg (or another prefix of the name)"


@dataclass(frozen=True)
class RowInfo:
    """What the command line says about every row (thesis 3.1: the zoom of the
    optimal view is the user's, inherited by its offset images)."""

    scene_id: str  # for centred images named without @<scene>
    subset: str = "train"
    is_plant: bool = False
    zoom: int = 0
    source: str = "phone"


@dataclass
class LabelRun:
    rows: list[LabelRow] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)


def label_folders(
    plan: Plan, out_csv: Path, info: RowInfo, settings: OffsetSettings = OffsetSettings(), progress: bool = True
) -> LabelRun:
    """A row for each centred image (x = y = 0, as the thesis stored them) and
    for each offset image that gets a trusted label; a problem for each other."""
    run = LabelRun(problems=list(plan.problems))
    total = sum(len(paths) for paths in plan.offsets.values()) + len(plan.centred)
    with tqdm(total=total, desc="labelling", unit="image", disable=not progress) as bar:
        for name, centred_path in sorted(plan.centred.items()):
            offsets = plan.offsets.get(name, [])
            object_id, scene_id = split_name(name)
            own = replace(info, scene_id=scene_id or info.scene_id)
            _label_object(object_id, centred_path, offsets, out_csv, own, settings, run)
            bar.update(1 + len(offsets))
    return run


def _label_object(
    object_id: str,
    centred_path: Path,
    offset_paths: list[Path],
    out_csv: Path,
    info: RowInfo,
    settings: OffsetSettings,
    run: LabelRun,
) -> None:
    """The centred image's features are found once and matched to each offset image."""
    try:
        centred = detect_features(load_image(centred_path), settings)
    except ImageError as error:
        run.problems.append(Problem(str(centred_path), str(error)))
        run.problems += [Problem(str(p), f"its centred partner {centred_path} is unusable") for p in offset_paths]
        return
    run.rows.append(_row(centred_path, object_id, 0.0, 0.0, centred.size, out_csv, info))
    for path in offset_paths:
        problem_or_row = _label_offset(path, centred, centred_path, object_id, out_csv, info, settings)
        if isinstance(problem_or_row, Problem):
            run.problems.append(problem_or_row)
        else:
            run.rows.append(problem_or_row)


def _label_offset(
    path: Path,
    centred: Features,
    centred_path: Path,
    object_id: str,
    out_csv: Path,
    info: RowInfo,
    settings: OffsetSettings,
) -> LabelRow | Problem:
    try:
        offset = detect_features(load_image(path), settings)
    except ImageError as error:
        return Problem(str(path), str(error))
    estimate = estimate_from_matches(match_features(centred, offset, settings), settings=settings)
    if not estimate.ok:
        sizes = f"{centred.size[0]}×{centred.size[1]} against {offset.size[0]}×{offset.size[1]}"
        return Problem(str(path), f"no label against {centred_path.name} ({sizes}): {estimate.reason}")
    return _row(
        path,
        object_id,
        estimate.x_px,
        estimate.y_px,
        offset.size,
        out_csv,
        info,
        centred_image=stored_name(centred_path, out_csv),
        matches=estimate.matches,
        inliers=estimate.inliers,
    )


def _row(
    path: Path, object_id: str, x_px: float, y_px: float, size: tuple[int, int], out_csv: Path, info: RowInfo, **extra
) -> LabelRow:
    return LabelRow.from_pixels(
        image=stored_name(path, out_csv),
        object_id=object_id,
        scene_id=info.scene_id,
        subset=info.subset,
        is_plant=info.is_plant,
        x_px=x_px,
        y_px=y_px,
        width=size[0],
        height=size[1],
        zoom=info.zoom,
        source=info.source,
        **extra,
    )
