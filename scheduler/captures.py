"""The captures folder (SPEC §9):

    captures/<YYYY-MM-DD>/<plant_id>_<YYYY-MM-DD-HH-MM-SS>.png   the image
    captures/<YYYY-MM-DD>/<plant_id>_<YYYY-MM-DD-HH-MM-SS>.json  its sidecar
    captures/manifest.csv                                         one row per attempt

An image and its sidecar are each written to a temporary file and renamed; the
manifest row is appended (one write, flushed and fsynced) only once both are
safe, so a crash leaves at worst an image without a row, never a row without
its image or half an image. A manifest whose last line was cut by a crash is
repaired on open. The names parse with PlantCV's workflow
(``filename_metadata = ["id", "timestamp"]``, delimiter ``_``,
``timestampformat = "%Y-%m-%d-%H-%M-%S"``).
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.files import atomic_write_image, atomic_write_text, fsync_dir

TIMESTAMP_FORMAT = "%Y-%m-%d-%H-%M-%S"
MANIFEST_NAME = "manifest.csv"
MANIFEST_COLUMNS = (
    "night", "plant_id", "status", "image", "sidecar", "time", "pan", "tilt", "zoom", "steps",
    "converged", "policy", "model_id", "calibration_id", "rig_seconds", "fallback", "error",
    "truth_dx", "truth_dy", "truth_zoom",
)


@dataclass(frozen=True)
class CapturePaths:
    image: Path
    sidecar: Path


class CaptureStore:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest = self.root / MANIFEST_NAME
        repair_manifest(self.manifest)

    def paths(self, night: dt.date, plant_id: str, taken: dt.datetime) -> CapturePaths:
        """File names for a capture; a name already taken moves on by a second,
        so two captures can never overwrite each other."""
        folder = self.root / night.isoformat()
        while True:
            stem = f"{plant_id}_{taken.strftime(TIMESTAMP_FORMAT)}"
            image = folder / f"{stem}.png"
            if not image.exists():
                return CapturePaths(image, folder / f"{stem}.json")
            taken += dt.timedelta(seconds=1)

    def save(self, paths: CapturePaths, frame_bgr: np.ndarray, sidecar: dict[str, Any]) -> None:
        atomic_write_image(paths.image, frame_bgr)
        atomic_write_text(paths.sidecar, json.dumps(sidecar, indent=2, default=_json_value) + "\n")

    def append(self, row: dict[str, Any]) -> None:
        """Append one manifest row in a single write, then fsync it."""
        unknown = set(row) - set(MANIFEST_COLUMNS)
        if unknown:
            raise ValueError(f"not manifest columns: {sorted(unknown)}")
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=MANIFEST_COLUMNS, lineterminator="\n")
        new = not self.manifest.exists() or self.manifest.stat().st_size == 0
        if new:
            writer.writeheader()
        writer.writerow({key: _cell(row.get(key)) for key in MANIFEST_COLUMNS})
        with open(self.manifest, "a", encoding="utf-8", newline="") as handle:
            handle.write(buffer.getvalue())
            handle.flush()
            os.fsync(handle.fileno())
        if new:
            fsync_dir(self.root)

    def rows(self) -> list[dict[str, str]]:
        return read_manifest(self.manifest)

    def relative(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()


def read_manifest(path: str | Path) -> list[dict[str, str]]:
    path = Path(path)
    if not path.exists():
        return []
    with open(path, encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


def repair_manifest(path: Path) -> bool:
    """Drop a last line that a crash cut short (no trailing newline). Returns
    whether anything was cut."""
    if not path.exists() or path.stat().st_size == 0:
        return False
    with open(path, "rb+") as handle:
        data = handle.read()
        if data.endswith(b"\n"):
            return False
        handle.truncate(data.rfind(b"\n") + 1)
        handle.flush()
        os.fsync(handle.fileno())
    return True


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _json_value(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, (dt.datetime, dt.date)):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")
