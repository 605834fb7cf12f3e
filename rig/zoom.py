"""Zoom levels (docs/conventions.md, Zoom levels): level n = 0..16 keeps the
centred window of (1 − n/20) of the width and height. Digital zoom crops that
window and scales it back to the sensor size for the policy, so every frame it
sees has the same size and a level-n frame is what a lens of focal length
f₀ / (1 − n/20) would see; an optical-zoom backend maps level n to that focal
length instead. The night saves the window's own pixels (``crop``), not the
scaled copy, unless the site asks for the scaled one."""

from __future__ import annotations

import math

import cv2
import numpy as np

Z_MAX = 16


def window_fraction(level: int) -> float:
    """Share of the width (and height) a zoom level keeps."""
    return 1.0 - level / 20.0


def focal_scale(level: int) -> float:
    """How much a zoom level multiplies the focal length."""
    return 1.0 / window_fraction(level)


def check_level(level: int) -> int:
    if not isinstance(level, (int, np.integer)) or not 0 <= level <= Z_MAX:
        raise ValueError(f"zoom level must be an integer 0..{Z_MAX}, got {level!r}")
    return int(level)


def clamp_level(level: int) -> int:
    return int(min(max(level, 0), Z_MAX))


class DigitalZoom:
    """Zoom by centre crop, as the thesis rig did (its lens was fixed)."""

    def __init__(self, level: int = 0):
        self.level = check_level(level)

    def set_level(self, level: int) -> None:
        self.level = check_level(level)

    pixels = "native-crop"  # what a saved image holds: the sensor's own pixels of the window

    def crop(self, frame: np.ndarray) -> np.ndarray:
        """The level's centred window, at the sensor's own pixels."""
        if self.level == 0:
            return frame
        height, width = frame.shape[:2]
        keep = window_fraction(self.level)
        crop_w, crop_h = round(width * keep), round(height * keep)
        x0, y0 = (width - crop_w) // 2, (height - crop_h) // 2
        return frame[y0 : y0 + crop_h, x0 : x0 + crop_w]

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """The window scaled back to the sensor's size: what a policy is shown."""
        if self.level == 0:
            return frame
        height, width = frame.shape[:2]
        return cv2.resize(self.crop(frame), (width, height), interpolation=cv2.INTER_LINEAR)


def framing_level(extent_w: float, extent_h: float, level: int, fill: float = 0.8) -> int:
    """The zoom level that frames a subject whole: the highest level at which
    its extent fills at most ``fill`` of the frame's width and height.
    ``extent_w``/``extent_h`` are fractions of the current frame, seen at ``level``."""
    keep = window_fraction(level)
    needed = max(extent_w * keep, extent_h * keep) / fill
    return clamp_level(int(math.floor(20.0 * (1.0 - needed) + 1e-9)))
