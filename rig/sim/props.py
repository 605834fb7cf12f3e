"""Things on the bench that are not the subject: pots, plant labels, tools,
trays, boxes and other everyday objects, some of them green. Each is a BGRA
sprite with a physical size in metres, like a plant (see plants.py)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from rig.sim import textures

KINDS = ("pot", "label", "tool", "tray", "box", "ball", "glove", "cable")
# Green things that are not plants, for the photo world: a vegetation index
# finds them all, so a policy must tell them apart by shape, texture and colour.
GREEN_KINDS = ("fruit", "moss", "plastic", "card", "glove")


@dataclass(frozen=True)
class Prop:
    kind: str
    seed: int
    size_m: tuple[float, float]

    def sprite(self, day: int = 0) -> tuple[np.ndarray, tuple[float, float]]:
        return _sprite(self), self.size_m

    @classmethod
    def random(cls, rng: np.random.Generator, kind: str | None = None) -> Prop:
        kind = kind or str(rng.choice(KINDS))
        low, high = {
            "pot": (0.09, 0.16),
            "label": (0.03, 0.07),
            "tool": (0.12, 0.25),
            "tray": (0.15, 0.3),
            "box": (0.06, 0.18),
            "ball": (0.04, 0.1),
            "glove": (0.1, 0.18),
            "cable": (0.2, 0.5),
            "fruit": (0.05, 0.09),
            "moss": (0.1, 0.25),
            "plastic": (0.08, 0.2),
            "card": (0.08, 0.15),
            "side-pot": (0.09, 0.14),
            "stake": (0.008, 0.015),
        }[kind]
        width = float(rng.uniform(low, high))
        aspect = _aspect(rng, kind)
        return cls(kind=kind, seed=int(rng.integers(2**31)), size_m=(width, width / float(aspect)))


def _aspect(rng: np.random.Generator, kind: str) -> float:
    """Width over height. The bench's kinds draw exactly as they always did, so
    that a seed gives the same procedural bench as before the photo world's kinds."""
    if kind in KINDS:
        return {
            "pot": 1.0,
            "ball": 1.0,
            "label": rng.uniform(1.5, 3),
            "tool": rng.uniform(0.15, 0.3),
            "cable": rng.uniform(0.05, 0.15),
            "glove": rng.uniform(1.2, 1.6),
        }.get(kind, rng.uniform(0.5, 1.5))
    low, high = {"fruit": (1.1, 1.4), "card": (1.3, 1.6), "side-pot": (1.0, 1.3), "stake": (0.05, 0.1)}.get(
        kind, (0.5, 1.5)
    )
    return rng.uniform(low, high)


@functools.lru_cache(maxsize=512)
def _sprite(prop: Prop) -> np.ndarray:
    rng = np.random.default_rng(prop.seed)
    w_m, h_m = prop.size_m
    scale = 256 / max(w_m, h_m)
    size = (max(8, int(h_m * scale)), max(8, int(w_m * scale)))
    draw = {
        "pot": _pot,
        "label": _label,
        "tool": _tool,
        "tray": _tray,
        "box": _box,
        "ball": _ball,
        "glove": _glove,
        "cable": _cable,
        "fruit": _fruit,
        "moss": _moss,
        "plastic": _plastic,
        "card": _card,
        "side-pot": _side_pot,
        "stake": _stake,
    }[prop.kind]
    return draw(rng, size)


def _with_alpha(colour: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return np.dstack([np.clip(colour, 0, 255).astype(np.uint8), alpha.astype(np.uint8)])


def _ellipse_alpha(size: tuple[int, int], fill: float = 0.98) -> np.ndarray:
    h, w = size
    alpha = np.zeros((h, w), np.uint8)
    cv2.ellipse(alpha, (w // 2, h // 2), (int(w * fill / 2), int(h * fill / 2)), 0, 0, 360, 255, -1, cv2.LINE_AA)
    return alpha


def _pot(rng, size):
    """A round pot seen from above: a rim ring around dark soil."""
    h, w = size
    base = rng.choice(
        [np.array([60, 90, 170.0]), np.array([35, 35, 35.0]), np.array([60, 120, 70.0]), np.array([200, 200, 200.0])]
    )
    colour = textures.tinted_noise(rng, size, base * rng.uniform(0.8, 1.1), 0.15).astype(np.float32)
    soil = textures.tinted_noise(rng, size, np.array([30, 45, 60.0]), 0.6)
    inner = np.zeros((h, w), np.uint8)
    cv2.ellipse(inner, (w // 2, h // 2), (int(w * 0.4), int(h * 0.4)), 0, 0, 360, 255, -1, cv2.LINE_AA)
    k = inner[..., None] / 255.0
    return _with_alpha(colour * (1 - k) + soil * k, _ellipse_alpha(size))


def _label(rng, size):
    h, w = size
    paper = np.array([235, 240, 240.0]) * rng.uniform(0.85, 1.0) if rng.random() < 0.7 else rng.uniform(80, 250, 3)
    colour = np.ones((h, w, 3), np.float32) * paper
    text = "".join(rng.choice(list("ABCDEFGH0123456789-")) for _ in range(int(rng.integers(3, 8))))
    cv2.putText(
        colour, text, (2, int(h * 0.7)), cv2.FONT_HERSHEY_SIMPLEX, h / 45, (20, 20, 20), max(1, h // 20), cv2.LINE_AA
    )
    return _with_alpha(colour, np.full((h, w), 255, np.uint8))


def _tool(rng, size):
    """A hand tool: a metal blade and a coloured handle."""
    h, w = size
    colour = np.zeros((h, w, 3), np.float32)
    split = int(w * rng.uniform(0.35, 0.6))
    colour[:, :split] = textures.tinted_noise(rng, (h, split), np.array([150, 150, 155.0]), 0.2)
    colour[:, split:] = rng.uniform(20, 230, 3)
    alpha = np.zeros((h, w), np.uint8)
    cv2.ellipse(alpha, (split // 2, h // 2), (split // 2, h // 2), 0, 0, 360, 255, -1, cv2.LINE_AA)
    cv2.rectangle(alpha, (split, h // 4), (w - 1, 3 * h // 4), 255, -1)
    return _with_alpha(colour, alpha)


def _tray(rng, size):
    h, w = size
    base = rng.choice([np.array([30, 30, 30.0]), np.array([50, 110, 60.0]), np.array([140, 90, 40.0])])
    colour = textures.tinted_noise(rng, size, base, 0.2).astype(np.float32)
    cells = int(rng.integers(2, 5))
    for i in range(1, cells):
        cv2.line(colour, (w * i // cells, 0), (w * i // cells, h), tuple(base * 0.6), max(1, w // 60))
    return _with_alpha(colour, np.full((h, w), 255, np.uint8))


def _box(rng, size):
    """A box or packet printed with a real photograph."""
    return _with_alpha(textures.photo_tile(rng, size).astype(np.float32), np.full(size, 255, np.uint8))


def _ball(rng, size):
    colour = np.ones(size + (3,), np.float32) * rng.uniform(20, 250, 3)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    highlight = np.exp(-(((xx - w * 0.35) ** 2 + (yy - h * 0.35) ** 2) / (0.05 * w * h)))
    return _with_alpha(colour * (0.7 + 0.5 * highlight[..., None]), _ellipse_alpha(size))


def _glove(rng, size):
    """Green gardening glove: a deliberate false positive for vegetation indices."""
    base = np.array([50, 160, 70.0]) * rng.uniform(0.7, 1.2) if rng.random() < 0.6 else rng.uniform(30, 230, 3)
    colour = textures.tinted_noise(rng, size, base, 0.3)
    alpha = _ellipse_alpha(size, 0.9)
    h, w = size
    for finger in range(4):
        x = int(w * (0.55 + 0.12 * finger))
        cv2.line(
            alpha,
            (int(w * 0.5), h // 2),
            (min(w - 2, x + w // 5), int(h * (0.15 + 0.22 * finger))),
            255,
            max(2, h // 8),
        )
    return _with_alpha(colour.astype(np.float32), alpha)


def _cable(rng, size):
    h, w = size
    colour = np.ones((h, w, 3), np.float32) * rng.uniform(10, 240, 3)
    alpha = np.zeros((h, w), np.uint8)
    xs = np.linspace(0, w - 1, 20)
    ys = h / 2 + np.sin(xs / w * rng.uniform(3, 9)) * h * 0.3
    cv2.polylines(alpha, [np.stack([xs, ys], 1).astype(np.int32)], False, 255, max(2, h // 6), cv2.LINE_AA)
    return _with_alpha(colour, alpha)


def _green(rng: np.random.Generator) -> np.ndarray:
    """A plant-like green (BGR): yellow-green to blue-green, light or dark."""
    return np.array([rng.uniform(20, 90), rng.uniform(110, 200), rng.uniform(30, 130)])


def _fruit(rng, size):
    """A lime or green apple: a smooth, glossy, almost perfectly convex green blob."""
    colour = textures.tinted_noise(rng, size, _green(rng), 0.08, scales=(32, 8)).astype(np.float32)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    shade = 0.75 + 0.45 * np.exp(-(((xx - w * 0.35) ** 2 + (yy - h * 0.3) ** 2) / (0.06 * w * h)))
    return _with_alpha(colour * shade[..., None], _ellipse_alpha(size))


def _moss(rng, size):
    """A foliage-coloured textile or moss mat: green and strongly textured, but a full rectangle."""
    colour = textures.tinted_noise(rng, size, _green(rng) * 0.8, 0.7, scales=(24, 6, 2))
    return _with_alpha(colour.astype(np.float32), np.full(size, 255, np.uint8))


def _plastic(rng, size):
    """A green plastic lid, tray insert or watering can: one flat green, rounded corners."""
    colour = np.ones(size + (3,), np.float32) * _green(rng) * rng.uniform(0.8, 1.1)
    h, w = size
    alpha = np.zeros((h, w), np.uint8)
    r = max(2, int(min(h, w) * 0.12))
    cv2.rectangle(alpha, (r, 0), (w - r - 1, h - 1), 255, -1)
    cv2.rectangle(alpha, (0, r), (w - 1, h - r - 1), 255, -1)
    for cx, cy in ((r, r), (w - r - 1, r), (r, h - r - 1), (w - r - 1, h - r - 1)):
        cv2.circle(alpha, (cx, cy), r, 255, -1, cv2.LINE_AA)
    return _with_alpha(colour, alpha)


def _card(rng, size):
    """A colour-checker card: a grid of flat patches on black, some of them green."""
    h, w = size
    colour = np.full((h, w, 3), 25, np.float32)
    rows, cols = 4, 6
    for r in range(rows):
        for c in range(cols):
            patch = _green(rng) if rng.random() < 0.25 else rng.uniform(20, 240, 3)
            y0, x0 = int(h * (r + 0.12) / rows), int(w * (c + 0.12) / cols)
            colour[y0 : int(h * (r + 0.88) / rows), x0 : int(w * (c + 0.88) / cols)] = patch
    return _with_alpha(colour, np.full((h, w), 255, np.uint8))


def _side_pot(rng, size):
    """A pot seen from the side (it stands upright facing the rig): a tapered body under a rim."""
    h, w = size
    base = rng.choice(
        [
            np.array([60, 90, 170.0]),
            np.array([35, 35, 35.0]),
            np.array([50, 130, 60.0]),
            np.array([220, 220, 220.0]),
            np.array([40, 120, 220.0]),
        ]
    )
    colour = textures.tinted_noise(rng, size, base * rng.uniform(0.8, 1.1), 0.1).astype(np.float32)
    xx = np.arange(w, dtype=np.float32)[None, :] / max(w - 1, 1)
    colour *= (0.75 + 0.5 * np.clip(np.sin(np.pi * xx), 0, 1) ** 0.5)[..., None]  # a round body is darker at its sides
    alpha = np.zeros((h, w), np.uint8)
    rim = max(2, h // 8)
    cv2.rectangle(alpha, (0, 0), (w - 1, rim), 255, -1)
    inset = int(w * 0.12)
    cv2.fillPoly(
        alpha,
        [np.array([[inset // 2, rim], [w - 1 - inset // 2, rim], [w - 1 - inset, h - 1], [inset, h - 1]], np.int32)],
        255,
        cv2.LINE_AA,
    )
    return _with_alpha(colour, alpha)


def _stake(rng, size):
    """A plant stake or label stick standing in the pot: white, yellow, bamboo or green."""
    base = [np.array([235, 240, 240.0]), np.array([40, 200, 230.0]), np.array([90, 160, 200.0]), _green(rng)][
        int(rng.integers(4))
    ]
    colour = textures.tinted_noise(rng, size, base, 0.1).astype(np.float32)
    return _with_alpha(colour, np.full(size, 255, np.uint8))


@dataclass(frozen=True)
class EverydayObject:
    """A subject that is not a plant (the thesis's household objects): a
    rounded shape printed with a real photo, for the synthetic data set."""

    seed: int
    size_m: tuple[float, float]
    species: str = "object"

    @classmethod
    def random(cls, rng: np.random.Generator) -> EverydayObject:
        w = float(rng.uniform(0.06, 0.2))
        return cls(seed=int(rng.integers(2**31)), size_m=(w, w * float(rng.uniform(0.5, 1.5))))

    def sprite(self, day: int = 0) -> tuple[np.ndarray, tuple[float, float]]:
        return _object_sprite(self), self.size_m


@functools.lru_cache(maxsize=256)
def _object_sprite(obj: EverydayObject) -> np.ndarray:
    rng = np.random.default_rng(obj.seed)
    w_m, h_m = obj.size_m
    scale = 320 / max(w_m, h_m)
    size = (int(h_m * scale), int(w_m * scale))
    colour = textures.photo_tile(rng, size).astype(np.float32)
    shape = rng.choice(["ellipse", "rounded", "polygon"])
    h, w = size
    alpha = np.zeros((h, w), np.uint8)
    if shape == "ellipse":
        alpha = _ellipse_alpha(size, 0.95)
    elif shape == "rounded":
        r = int(min(h, w) * 0.2)
        cv2.rectangle(alpha, (r, 0), (w - r, h - 1), 255, -1)
        cv2.rectangle(alpha, (0, r), (w - 1, h - r), 255, -1)
        for cx, cy in ((r, r), (w - r, r), (r, h - r), (w - r, h - r)):
            cv2.circle(alpha, (cx, cy), r, 255, -1, cv2.LINE_AA)
    else:
        n = int(rng.integers(5, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = rng.uniform(0.35, 0.5, n)
        pts = np.stack([w / 2 + radii * w * np.cos(angles), h / 2 + radii * h * np.sin(angles)], 1)
        cv2.fillPoly(alpha, [pts.astype(np.int32)], 255, cv2.LINE_AA)
    return _with_alpha(colour, alpha)
