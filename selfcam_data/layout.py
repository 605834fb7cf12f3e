"""A data set folder on disk, in one place: what every writer (``collect``,
``synth``, ``label``, ``review``) writes where, and where the input pipeline
(``selfcam_jax.data``) finds it (docs/conventions.md, Labels CSV; docs/datasets.md).

    labels.csv                         one row per image (selfcam_data.labels)
    images/<scene>/<object>_<angle>_<k>.png   k = 0 is the centred image
    masks/                             mirrors images/: the subject's 0/255 mask (simulated rigs)
    recipe.json, report.json           what ``synth`` was asked for, and what it made
    parts/<scene>.csv, parts/<scene>.json   ``synth``'s finished scenes (a rerun resumes)
    preview.png                        ``collect``'s live preview while the operator centres

Image paths in a labels CSV are stored as written; a relative path is relative
to the folder the CSV is in, so a data set folder can be moved whole.
``review`` writes its cleaned copy, removal log and contact sheets beside the
CSV it reviews (``review_outputs``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from rig.files import atomic_write_image

LABELS_CSV = "labels.csv"
IMAGES_FOLDER = "images"
MASKS_FOLDER = "masks"
RECIPE_JSON = "recipe.json"
REPORT_JSON = "report.json"
PREVIEW_PNG = "preview.png"  # collect: the live view while the operator centres
PARTS_FOLDER = "parts"


def image_name(scene_id: str, object_id: str, angle: int, k: int) -> str:
    """The labels-CSV path of the k-th image of one object at one angle."""
    return f"{IMAGES_FOLDER}/{scene_id}/{object_id}_{angle}_{k}.png"


def mask_name(image: str) -> str:
    """The mask of an image: the first ``images`` folder of its path becomes
    ``masks`` (an image outside any ``images`` folder has its mask in ``masks/``)."""
    parts = PurePosixPath(Path(image).as_posix()).parts
    if IMAGES_FOLDER in parts:
        index = parts.index(IMAGES_FOLDER)
        return str(PurePosixPath(*parts[:index], MASKS_FOLDER, *parts[index + 1 :]))
    return f"{MASKS_FOLDER}/{image}"


def resolve_image(csv_path: str | Path, image: str) -> Path:
    """Where a row's image is: relative paths are relative to the CSV's folder."""
    path = Path(image)
    return path if path.is_absolute() else Path(csv_path).parent / path


def stored_name(path: Path, csv_path: Path) -> str:
    """An image file's path as a CSV at ``csv_path`` stores it: relative to its folder."""
    return Path(os.path.relpath(path.resolve(), csv_path.resolve().parent)).as_posix()


def moved_name(image: str, from_csv: str | Path, to_csv: str | Path) -> str:
    """A stored image path rewritten for a CSV in another folder, naming the same file."""
    if not image or Path(image).is_absolute():
        return image
    target = os.path.abspath(resolve_image(from_csv, image))
    return Path(os.path.relpath(target, os.path.abspath(Path(to_csv).parent))).as_posix()


def part_paths(root: Path, scene_id: str) -> tuple[Path, Path]:
    """A finished ``synth`` scene's rows (written last: its presence marks the scene done) and summary."""
    return root / PARTS_FOLDER / f"{scene_id}.csv", root / PARTS_FOLDER / f"{scene_id}.json"


def review_outputs(csv_path: Path) -> tuple[Path, Path, Path]:
    """(cleaned CSV, removal log, sheets folder) that ``review`` writes beside the original."""
    stem = csv_path.with_suffix("")
    return (
        stem.with_name(stem.name + ".clean.csv"),
        stem.with_name(stem.name + ".removed.csv"),
        stem.with_name(stem.name + "_review"),
    )


class Layout:
    """Writes a data set's images and masks where the names above say, stored
    resized to ``store_size`` (width, height) when given (labels are
    normalised, so they do not change; the pixel offsets are scaled with the image)."""

    def __init__(
        self,
        root: Path,
        store_size: tuple[int, int] | None = None,
        finish: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        self.root = Path(root)
        self.store_size = store_size
        self.finish = finish  # last touch on a stored image (e.g. JPEG artefacts)

    @property
    def csv(self) -> Path:
        return self.root / LABELS_CSV

    def size_of(self, frame: np.ndarray) -> tuple[int, int]:
        return self.store_size or (frame.shape[1], frame.shape[0])

    def save_image(self, name: str, frame: np.ndarray) -> None:
        stored = self._resized(frame)
        atomic_write_image(self.root / name, self.finish(stored) if self.finish else stored)

    def save_mask(self, image: str, mask: np.ndarray) -> None:
        # Area-average then threshold: a resized mask stays 0/255 and keeps its outline.
        stored = self._resized(mask)
        atomic_write_image(self.root / mask_name(image), np.where(stored >= 128, 255, 0).astype(np.uint8))

    def _resized(self, image: np.ndarray) -> np.ndarray:
        if self.store_size is None or self.store_size == (image.shape[1], image.shape[0]):
            return image
        return cv2.resize(image, self.store_size, interpolation=cv2.INTER_AREA)
