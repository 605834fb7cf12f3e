"""Surface textures for the simulated world: procedural ones (soil, wood,
cloth, noise) and real photographs (scikit-image's bundled photos, and the
shared plant photos when ``../shared/data`` exists), so a policy trained here
meets real image statistics."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
# Photos that ship inside the scikit-image wheel (no download needed).
SKIMAGE_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "retina",
    "colorwheel",
    "camera",
    "brick",
    "grass",
    "gravel",
    "coins",
    "horse",
    "moon",
    "text",
    "page",
)


@functools.cache
def photo(name: str) -> np.ndarray:
    """A scikit-image photo as a BGR uint8 image."""
    import skimage.data

    image = getattr(skimage.data, name)()
    if image.dtype == bool:  # the horse silhouette is a binary image
        image = image.astype(np.uint8) * 255
    if image.ndim == 2:
        image = np.stack([image] * 3, axis=-1)
    return np.ascontiguousarray(image[..., :3][..., ::-1])


def photo_names() -> tuple[str, ...]:
    return SKIMAGE_PHOTOS


def smooth_noise(rng: np.random.Generator, size: tuple[int, int], scale: float) -> np.ndarray:
    """Band-limited noise in [0, 1] of shape (h, w): white noise blurred at ``scale`` px."""
    h, w = size
    small = (max(2, int(w / scale)), max(2, int(h / scale)))
    coarse = rng.random((small[1], small[0])).astype(np.float32)
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    lo, hi = float(field.min()), float(field.max())
    return (field - lo) / max(hi - lo, 1e-6)


def tinted_noise(
    rng: np.random.Generator,
    size: tuple[int, int],
    base_bgr: np.ndarray,
    contrast: float,
    scales: tuple[float, ...] = (64, 16, 4),
) -> np.ndarray:
    """A surface of one colour with multi-scale mottling (soil, cloth, paint)."""
    field = sum(smooth_noise(rng, size, s) * (0.5**i) for i, s in enumerate(scales))
    field = field / sum(0.5**i for i in range(len(scales))) - 0.5
    # float32 throughout: a bench texture is 12 megapixels, and float64 doubles its build time
    image = np.asarray(base_bgr, np.float32)[None, None, :] * (1.0 + np.float32(contrast) * field[..., None])
    return np.clip(image, 0, 255).astype(np.uint8)


def wood(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    y = np.arange(h, dtype=np.float32)[:, None]
    warp = smooth_noise(rng, size, 80) * 40
    rings = 0.5 + 0.5 * np.sin((y + warp) / rng.uniform(4, 12))
    base = np.array([60, 110, 160], np.float32) * rng.uniform(0.6, 1.2)
    image = base * (0.75 + 0.35 * rings[..., None])
    return np.clip(image, 0, 255).astype(np.uint8)


def photo_tile(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A random crop of a random real photo, resized to ``size`` (h, w)."""
    image = photo(SKIMAGE_PHOTOS[rng.integers(len(SKIMAGE_PHOTOS))])
    ih, iw = image.shape[:2]
    ch, cw = int(ih * rng.uniform(0.4, 1.0)), int(iw * rng.uniform(0.4, 1.0))
    y0, x0 = rng.integers(0, ih - ch + 1), rng.integers(0, iw - cw + 1)
    tile = cv2.resize(image[y0 : y0 + ch, x0 : x0 + cw], (size[1], size[0]), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        tile = tile[:, ::-1]
    return np.ascontiguousarray(tile)


def surface(rng: np.random.Generator, size: tuple[int, int], cluttered: bool) -> np.ndarray:
    """A bench or wall surface. Uncluttered scenes get a plain light surface
    (the thesis's white-background set); cluttered ones get wood, soil, cloth,
    or real photographs tiled together."""
    if not cluttered:
        grey = rng.uniform(170, 245)
        tint = np.array([grey, grey, grey], np.float32) * rng.uniform(0.93, 1.0, size=3)
        return tinted_noise(rng, size, tint, contrast=0.06)
    kind = rng.choice(["wood", "soil", "cloth", "photos"], p=[0.25, 0.2, 0.15, 0.4])
    if kind == "wood":
        return wood(rng, size)
    if kind == "photos":
        return photo_mosaic(rng, size)
    base = rng.uniform(30, 200, size=3).astype(np.float32)
    if kind == "soil":
        base = np.array([40, 60, 85], np.float32) * rng.uniform(0.6, 1.4)
    return tinted_noise(rng, size, base, contrast=0.5 if kind == "soil" else 0.25)


def photo_mosaic(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A surface made of several real photos side by side (posters, boxes, shelves)."""
    h, w = size
    canvas = np.empty((h, w, 3), np.uint8)
    x = 0
    while x < w:
        tile_w = int(min(w - x, rng.uniform(0.2, 0.6) * w))
        y = 0
        while y < h:
            tile_h = int(min(h - y, rng.uniform(0.3, 1.0) * h))
            canvas[y : y + tile_h, x : x + tile_w] = photo_tile(rng, (tile_h, tile_w))
            y += tile_h
        x += tile_w
    return canvas


@functools.cache
def arabidopsis_series() -> tuple[np.ndarray, ...]:
    """The shared real plant growth series (12 days) as BGRA sprites with the
    black padding made transparent, oldest first; empty when not available."""
    folder = SHARED_DATA / "arabidopsis-topview"
    if not folder.is_dir():
        return ()
    sprites = []
    for path in sorted(folder.glob("*.jpg")):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            continue
        sprites.append(cut_out_plant(image))
    return tuple(sprites)


def cut_out_plant(image_bgr: np.ndarray) -> np.ndarray:
    """BGRA sprite of the green plant in a photo: alpha from the excess-green index."""
    b, g, r = [c.astype(np.float32) for c in cv2.split(image_bgr)]
    exg = 2 * g - r - b
    alpha = np.clip((exg - 10.0) * 8.0, 0, 255).astype(np.uint8)
    alpha = cv2.morphologyEx(alpha, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    alpha = cv2.GaussianBlur(alpha, (3, 3), 0)
    return np.dstack([image_bgr, alpha])
