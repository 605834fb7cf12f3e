"""Real plant photographs as things in the simulated world.

The assets under ``rig/sim/assets/`` are cut-outs of real plants (a BGR crop
and a 0/255 mask each) made once by ``scripts/make_plant_assets.py``, with
their licences and attribution (``assets/NOTICE.md``). A ``PhotoPlant``
shows one of them, or a series of photos of one plant over time so that it
grows night by night; its sprite's alpha is the plant's mask, so the world's
truth (box, centre, projected area) is exact for it. ``PhotoPrint`` is a
whole real photograph lying on the bench as clutter.

Some sources are kept for testing only: ``plant_series("train")`` (the
default everywhere) never returns them, and only a caller that asks for
``"test"`` gets them (see docs/real-plants.md).
"""

from __future__ import annotations

import csv
import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

ASSETS = Path(__file__).resolve().parent / "assets"
PLANT_SOURCES = ("train", "test", "all")
DAYS_PER_PHOTO = 2  # a series' photos are about two days apart


@dataclass(frozen=True)
class PlantAsset:
    """One row of ``assets/plants/index.tsv``."""

    file: str
    mask: str
    source: str
    view: str  # "top" (lies on the bench) or "side" (stands upright)
    species: str
    test_only: bool
    series: str
    stage: str
    metres_per_px: float
    licence: str


@functools.cache
def plant_assets() -> tuple[PlantAsset, ...]:
    with (ASSETS / "plants" / "index.tsv").open(newline="") as handle:
        rows = list(csv.DictReader(handle, delimiter="\t"))
    return tuple(
        PlantAsset(**{**row, "test_only": row["test_only"] == "yes", "metres_per_px": float(row["metres_per_px"])})
        for row in rows
    )


@functools.cache
def plant_series(which: str = "train") -> tuple[tuple[PlantAsset, ...], ...]:
    """The photo plants of the training sources, the test-only sources or all,
    each a series of one plant's photos, youngest first."""
    if which not in PLANT_SOURCES:
        raise ValueError(f"plant sources must be one of {', '.join(PLANT_SOURCES)}, got {which!r}")
    groups: dict[tuple[str, str], list[PlantAsset]] = {}
    for asset in plant_assets():
        if which == "all" or asset.test_only == (which == "test"):
            groups.setdefault((asset.source, asset.series), []).append(asset)
    return tuple(tuple(sorted(g, key=lambda a: _stage_key(a.stage))) for _, g in sorted(groups.items()))


def _stage_key(stage: str) -> tuple[int, str]:
    """Days after inoculation sort as numbers, dates as text."""
    try:
        return int(stage), ""
    except ValueError:
        return 0, stage


@functools.lru_cache(maxsize=256)
def load_cutout(asset: PlantAsset) -> np.ndarray:
    """The asset as a BGRA sprite, alpha = its mask. A side view is trimmed at
    the mask's lowest row, so the plant stands exactly on its pot."""
    image = cv2.imread(str(ASSETS / "plants" / asset.file), cv2.IMREAD_COLOR)
    mask = cv2.imread(str(ASSETS / "plants" / asset.mask), cv2.IMREAD_GRAYSCALE)
    if image is None or mask is None:
        raise FileNotFoundError(f"plant asset {asset.file} or its mask is missing under {ASSETS}")
    if asset.view == "side":
        bottom = int(np.flatnonzero(mask.any(axis=1))[-1]) + 1
        image, mask = image[:bottom], mask[:bottom]
    return np.dstack([image, np.where(mask > 127, 255, 0).astype(np.uint8)])


class PhotoPlant:
    """A real plant: ``sprite(day)`` → (BGRA uint8, (width_m, height_m)).

    The plant shows the photo of its series for the day (it starts at
    ``start`` and moves on every ``DAYS_PER_PHOTO`` days), tinted a little by
    ``tint`` (B, G, R gains) so that copies of one photo differ."""

    def __init__(
        self,
        series: tuple[PlantAsset, ...],
        start: int = 0,
        tint: tuple[float, float, float] = (1.0, 1.0, 1.0),
        flip: bool = False,
    ):
        self.series, self.start, self.tint, self.flip = series, start, tint, flip

    @classmethod
    def random(cls, rng: np.random.Generator, which: str = "train", view: str | None = None) -> PhotoPlant:
        pool = [s for s in plant_series(which) if view is None or s[0].view == view]
        series = pool[int(rng.integers(len(pool)))]
        return cls(
            series,
            start=int(rng.integers(max(1, len(series) - 2))),
            tint=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),
            flip=bool(rng.random() < 0.5),
        )

    @property
    def asset(self) -> PlantAsset:
        return self.series[0]

    @property
    def view(self) -> str:
        return self.asset.view

    @property
    def species(self) -> str:
        return self.asset.species

    def asset_on(self, day: int) -> PlantAsset:
        return self.series[min(len(self.series) - 1, self.start + max(int(day), 0) // DAYS_PER_PHOTO)]

    def sprite(self, day: int) -> tuple[np.ndarray, tuple[float, float]]:
        asset = self.asset_on(day)
        return _tinted(asset, self.tint, self.flip), _size_m(asset)


def _size_m(asset: PlantAsset) -> tuple[float, float]:
    h, w = load_cutout(asset).shape[:2]
    return w * asset.metres_per_px, h * asset.metres_per_px


@functools.lru_cache(maxsize=256)
def _tinted(asset: PlantAsset, tint: tuple[float, float, float], flip: bool) -> np.ndarray:
    sprite = load_cutout(asset).copy()
    sprite[..., :3] = np.clip(sprite[..., :3] * np.array(tint, np.float32), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(sprite[:, ::-1]) if flip else sprite


@functools.cache
def background_photos() -> tuple[np.ndarray, ...]:
    """Whole real photos kept as clutter only (seedling trays, a sugar-beet crate, a flower)."""
    return tuple(cv2.imread(str(p), cv2.IMREAD_COLOR) for p in sorted((ASSETS / "backgrounds").glob("*/*.jpg")))


@dataclass(frozen=True)
class PhotoPrint:
    """A real photograph lying on the bench (a print, a tray, a poster): clutter."""

    index: int
    size_m: tuple[float, float]

    @classmethod
    def random(cls, rng: np.random.Generator) -> PhotoPrint:
        index = int(rng.integers(len(background_photos())))
        h, w = background_photos()[index].shape[:2]
        width = float(rng.uniform(0.1, 0.3))
        return cls(index, (width, width * h / w))

    def sprite(self, day: int = 0) -> tuple[np.ndarray, tuple[float, float]]:
        return _print_sprite(self.index), self.size_m


@functools.cache
def _print_sprite(index: int) -> np.ndarray:
    image = background_photos()[index]
    return np.dstack([image, np.full(image.shape[:2], 255, np.uint8)])
