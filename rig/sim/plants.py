"""Procedural plants that grow day by day, and real plant photos.

A plant is drawn top-down as a BGRA sprite: leaves on a phyllotactic spiral
(the golden angle), each a tapered blade with a midrib, in a colour, shape and
count drawn from the plant's genome. ``sprite(day)`` returns the sprite and its
physical size in metres, so the same plant is larger and leafier each day.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from rig.sim import textures

GOLDEN_ANGLE = math.radians(137.508)
SPRITE_PX = 384


@dataclass(frozen=True)
class Genome:
    """Everything that makes one plant look unlike another."""

    seed: int
    species: str  # "rosette", "broadleaf", "grass", "succulent", "photo"
    max_leaves: int
    leaves_per_day: float
    mature_radius_m: float  # leaf length at maturity
    days_to_half_size: float
    aspect: float  # blade width / length
    taper: float  # >1: pointed tips
    curl: float  # bend of each blade
    hue_bgr: tuple[float, float, float]
    variegation: float
    start_day: float  # age on day 0

    @classmethod
    def random(cls, rng: np.random.Generator) -> Genome:
        species = rng.choice(["rosette", "broadleaf", "grass", "succulent", "photo"], p=[0.3, 0.25, 0.15, 0.1, 0.2])
        if species == "photo" and not textures.arabidopsis_series():
            species = "rosette"
        shape = {
            "rosette": (0.45, 1.2, 14),
            "broadleaf": (0.6, 1.0, 9),
            "grass": (0.08, 2.5, 16),
            "succulent": (0.35, 1.8, 18),
            "photo": (0.45, 1.2, 14),
        }[species]
        green = np.array([40, 150, 60], float) * rng.uniform(0.55, 1.25, size=3)
        green[1] = max(green[1], green[0] + 40, green[2] + 30)  # stays green, light or dark
        return cls(
            seed=int(rng.integers(2**31)),
            species=str(species),
            max_leaves=int(shape[2] * rng.uniform(0.7, 1.3)),
            leaves_per_day=float(rng.uniform(0.5, 1.2)),
            mature_radius_m=float(rng.uniform(0.05, 0.13)),
            days_to_half_size=float(rng.uniform(5, 14)),
            aspect=float(shape[0] * rng.uniform(0.75, 1.3)),
            taper=float(shape[1] * rng.uniform(0.8, 1.2)),
            curl=float(rng.uniform(-0.3, 0.3)),
            hue_bgr=tuple(float(c) for c in np.clip(green, 0, 255)),
            variegation=float(rng.uniform(0.0, 0.35)),
            start_day=float(rng.uniform(3, 10)),
        )

    def size_fraction(self, day: float) -> float:
        """Logistic growth: share of the mature leaf length reached on ``day``."""
        age = self.start_day + max(day, 0.0)
        return 1.0 / (1.0 + math.exp(-(age - self.days_to_half_size) / (0.35 * self.days_to_half_size)))

    def leaf_count(self, day: float) -> int:
        return int(min(self.max_leaves, 2 + (self.start_day + max(day, 0.0)) * self.leaves_per_day))


class Plant:
    """A growing plant: ``sprite(day)`` → (BGRA uint8, (width_m, height_m))."""

    def __init__(self, genome: Genome):
        self.genome = genome

    @property
    def species(self) -> str:
        return self.genome.species

    def sprite(self, day: int) -> tuple[np.ndarray, tuple[float, float]]:
        return _sprite(self.genome, int(day))


@functools.lru_cache(maxsize=256)
def _sprite(genome: Genome, day: int) -> tuple[np.ndarray, tuple[float, float]]:
    if genome.species == "photo":
        return _photo_sprite(genome, day)
    radius_m = genome.mature_radius_m * genome.size_fraction(day)
    canvas_m = 2.2 * radius_m
    image = _draw_leaves(genome, genome.leaf_count(day), SPRITE_PX)
    return image, (canvas_m, canvas_m)


def _draw_leaves(genome: Genome, count: int, size_px: int) -> np.ndarray:
    """Oldest (outer, largest) leaves first so younger ones lie on top."""
    rng = np.random.default_rng(genome.seed)
    supersample = 2
    side = size_px * supersample
    colour = np.zeros((side, side, 3), np.float32)
    alpha = np.zeros((side, side), np.float32)
    centre = side / 2
    max_len = side / 2.2
    for leaf in range(count):
        age_share = 1.0 - leaf / max(count, 1)  # 1 for the oldest leaf
        length = max_len * (0.35 + 0.65 * age_share) * rng.uniform(0.85, 1.1)
        angle = leaf * GOLDEN_ANGLE + rng.normal(0, 0.15)
        polygon = _blade(centre, length, angle, genome, rng)
        shade = np.array(genome.hue_bgr, np.float32) * rng.uniform(0.8, 1.15) * (0.8 + 0.3 * (1 - age_share))
        mask = np.zeros((side, side), np.uint8)
        cv2.fillPoly(mask, [polygon], 255, lineType=cv2.LINE_AA)
        leaf_alpha = mask.astype(np.float32) / 255.0
        colour = colour * (1 - leaf_alpha[..., None]) + shade * leaf_alpha[..., None]
        alpha = np.maximum(alpha, leaf_alpha)
        tip = polygon[len(polygon) // 2]
        midrib = tuple(int(round(v)) for v in (centre, centre))
        cv2.line(
            colour,
            midrib,
            (int(tip[0]), int(tip[1])),
            tuple(float(c) for c in shade * 1.25),
            max(1, side // 300),
            cv2.LINE_AA,
        )
    colour = _mottle(colour, alpha, genome, rng)
    colour = cv2.resize(colour, (size_px, size_px), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(alpha, (size_px, size_px), interpolation=cv2.INTER_AREA)
    return np.dstack([np.clip(colour, 0, 255), alpha * 255]).astype(np.uint8)


def _blade(centre: float, length: float, angle: float, genome: Genome, rng: np.random.Generator) -> np.ndarray:
    """Outline of one tapered, slightly curved leaf blade from the plant centre."""
    t = np.linspace(0.0, 1.0, 24)
    half_width = genome.aspect * length * 0.5 * np.sin(np.pi * t) ** (1.0 / genome.taper)
    half_width *= rng.uniform(0.85, 1.15)
    bend = genome.curl * length * t**2
    along = np.stack([np.cos(angle), np.sin(angle)])
    across = np.stack([-np.sin(angle), np.cos(angle)])
    spine = centre + np.outer(t * length, along) + np.outer(bend, across)
    left = spine + np.outer(half_width, across)
    right = spine - np.outer(half_width, across)
    outline = np.concatenate([left, right[::-1]])
    return np.round(outline).astype(np.int32)


def _mottle(colour: np.ndarray, alpha: np.ndarray, genome: Genome, rng: np.random.Generator) -> np.ndarray:
    """Leaf texture: low-frequency variegation plus fine speckle."""
    size = colour.shape[:2]
    patches = textures.smooth_noise(rng, size, 40) - 0.5
    speckle = textures.smooth_noise(rng, size, 3) - 0.5
    factor = 1.0 + genome.variegation * patches + 0.12 * speckle
    return colour * factor[..., None] * (alpha[..., None] > 0)


def _photo_sprite(genome: Genome, day: int) -> tuple[np.ndarray, tuple[float, float]]:
    """A real Arabidopsis photo of the matching growth stage, hue-shifted."""
    series = textures.arabidopsis_series()
    stage = genome.size_fraction(day)
    index = int(round(stage * (len(series) - 1)))
    sprite = series[index].copy()
    shift = np.random.default_rng(genome.seed).uniform(0.85, 1.15, size=3)
    sprite[..., :3] = np.clip(sprite[..., :3] * shift, 0, 255).astype(np.uint8)
    metres_per_px = 0.16 / max(sprite.shape[:2])  # the crops are about 16 cm across
    return sprite, (sprite.shape[1] * metres_per_px, sprite.shape[0] * metres_per_px)
