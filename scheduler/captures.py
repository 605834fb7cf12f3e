"""The captures folder (docs/conventions.md, Captures and file names):

    captures/<YYYY-MM-DD>/<plant_id>_<YYYY-MM-DD-HH-MM-SS>.png   the image
    captures/<YYYY-MM-DD>/<plant_id>_<YYYY-MM-DD-HH-MM-SS>.json  its sidecar
    captures/manifest.csv                                         one row per attempt

An image and its sidecar are each written to a temporary file and renamed,
the sidecar first: the image's rename is the moment a capture exists, so an
image on disk always has its sidecar. The manifest row is appended (one write,
flushed and fsynced) only once both are safe. A crash therefore leaves at
worst a temporary file, a sidecar without its image (an unfinished capture,
removed by ``remove_unfinished``) or a finished capture without its row
(``row_from_sidecar`` rebuilds it), never a row without its image or half an
image. A manifest whose last line was cut by a crash is repaired on open.
The names parse with PlantCV's workflow
(``filename_metadata = ["id", "timestamp"]``, delimiter ``_``,
``timestampformat = "%Y-%m-%d-%H-%M-%S"``).
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import logging
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.files import atomic_write_image, atomic_write_text, fsync_dir

log = logging.getLogger(__name__)

TIMESTAMP_FORMAT = "%Y-%m-%d-%H-%M-%S"
MANIFEST_NAME = "manifest.csv"
MANIFEST_COLUMNS = (
    "night",
    "plant_id",
    "status",
    "image",
    "sidecar",
    "time",
    "pan",
    "tilt",
    "zoom",
    "steps",
    "converged",
    "policy",
    "model_id",
    "calibration_id",
    "rig_seconds",
    "fallback",
    "error",
    "truth_dx",
    "truth_dy",
    "truth_zoom",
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
        repair_cut_line(self.manifest)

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
        """Sidecar first, image last: the image's rename commits the capture."""
        atomic_write_text(paths.sidecar, json.dumps(sidecar, indent=2, default=json_default) + "\n")
        atomic_write_image(paths.image, frame_bgr)

    def append(self, row: dict[str, Any]) -> None:
        """Append one manifest row in a single write, then fsync it."""
        unknown = set(row) - set(MANIFEST_COLUMNS)
        if unknown:
            raise ValueError(f"not manifest columns: {sorted(unknown)}")
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=MANIFEST_COLUMNS, lineterminator="\n")
        if not self.manifest.exists() or self.manifest.stat().st_size == 0:
            writer.writeheader()
        writer.writerow({key: _cell(row.get(key)) for key in MANIFEST_COLUMNS})
        append_durably(self.manifest, buffer.getvalue())

    def rows(self) -> list[dict[str, str]]:
        return read_manifest(self.manifest)

    def relative(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def night_folder(self, night: dt.date) -> Path:
        return self.root / night.isoformat()

    def free_bytes(self) -> int:
        return shutil.disk_usage(self.root).free

    def finished_captures(self, night: dt.date) -> Iterator[tuple[CapturePaths, dict[str, Any]]]:
        """Every capture of a night whose image is on disk, with its sidecar, in name order."""
        folder = self.night_folder(night)
        for image in sorted(folder.glob("*.png")) if folder.is_dir() else ():
            sidecar = image.with_suffix(".json")
            try:
                yield CapturePaths(image, sidecar), json.loads(sidecar.read_text(encoding="utf-8"))
            except (FileNotFoundError, json.JSONDecodeError) as error:
                # Never written by selfcam (the sidecar is renamed in first); leave it for a person.
                log.warning("%s: no readable sidecar (%s); left as it is", image, error)

    def remove_unfinished(self, night: dt.date) -> list[str]:
        """Delete what a crash left of captures that never finished: temporary
        files, and sidecars whose image was never renamed into place. Returns
        the removed paths (relative to the root)."""
        folder = self.night_folder(night)
        if not folder.is_dir():
            return []
        leftovers = [p for p in folder.glob(".*.tmp")]
        leftovers += [p for p in folder.glob("*.json") if not p.with_suffix(".png").exists()]
        for path in leftovers:
            path.unlink()
        if leftovers:
            fsync_dir(folder)
        return sorted(self.relative(p) for p in leftovers)


def row_from_sidecar(sidecar: dict[str, Any], image: str, sidecar_path: str) -> dict[str, Any]:
    """The manifest row of a finished capture, from its sidecar alone (so a row
    lost to a crash is rebuilt exactly as it would have been written)."""
    truth = sidecar.get("truth") or {}
    return {
        **{key: sidecar.get(key) for key in MANIFEST_COLUMNS if key in sidecar},
        "plant_id": sidecar["plant_id"],
        "image": image,
        "sidecar": sidecar_path,
        "truth_dx": truth.get("dx"),
        "truth_dy": truth.get("dy"),
        "truth_zoom": truth.get("optimal_zoom"),
    }


def read_manifest(path: str | Path) -> list[dict[str, str]]:
    path = Path(path)
    if not path.exists():
        return []
    with open(path, encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


def append_durably(path: Path, text: str) -> None:
    """Append whole lines in one write and fsync them (and the folder, for a new
    file): a crash loses at most the end of the last line, which
    ``repair_cut_line`` drops."""
    new = not path.exists()
    with open(path, "a", encoding="utf-8", newline="") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    if new:
        fsync_dir(path.parent)


def repair_cut_line(path: Path) -> bool:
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


repair_manifest = repair_cut_line


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, (dt.datetime, dt.date)):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")
