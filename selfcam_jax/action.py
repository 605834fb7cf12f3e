"""What a policy returns for one frame (docs/conventions.md, Actions and dead-bands): normalised offsets, a zoom
step, and the three direction classes derived from them through dead-bands."""

from __future__ import annotations

import math
from dataclasses import dataclass

NEGATIVE, NONE, POSITIVE = -1, 0, 1


@dataclass(frozen=True)
class DeadBands:
    """Below these magnitudes an axis counts as "no movement" (docs/conventions.md,
    Actions and dead-bands:
    half the first magnitude bin: 1/60 for x, 1/30 for y; zoom: dz = 0)."""

    x: float = 1.0 / 60.0
    y: float = 1.0 / 30.0
    zoom: int = 0

    def direction(self, value: float, band: float) -> int:
        if math.isnan(value):
            raise ValueError("offset is NaN")
        if abs(value) < band:  # "none" is strictly below the band
            return NONE
        return POSITIVE if value > 0 else NEGATIVE


@dataclass(frozen=True)
class Action:
    """One move: pan by dx, tilt by dy (normalised image offsets, positive =
    right / up), zoom by dz levels (positive = in)."""

    dx: float
    dy: float
    dz: int
    pan_dir: int
    tilt_dir: int
    zoom_dir: int
    saliency_found: bool = True  # False when the policy saw no subject at all

    @property
    def converged(self) -> bool:
        return self.pan_dir == NONE and self.tilt_dir == NONE and self.zoom_dir == NONE

    @classmethod
    def from_offsets(
        cls, dx: float, dy: float, dz: int, bands: DeadBands = DeadBands(), saliency_found: bool = True
    ) -> Action:
        pan_dir = bands.direction(dx, bands.x)
        tilt_dir = bands.direction(dy, bands.y)
        zoom_dir = bands.direction(float(dz), bands.zoom + 0.5)  # zoom steps are whole: |dz| <= zoom is "none"
        # A "none" direction means no move on that axis, so its magnitude is zeroed.
        return cls(
            dx=dx if pan_dir else 0.0,
            dy=dy if tilt_dir else 0.0,
            dz=int(dz) if zoom_dir else 0,
            pan_dir=pan_dir,
            tilt_dir=tilt_dir,
            zoom_dir=zoom_dir,
            saliency_found=saliency_found,
        )

    def as_dict(self) -> dict[str, object]:
        return {
            "dx": self.dx,
            "dy": self.dy,
            "dz": self.dz,
            "pan_dir": self.pan_dir,
            "tilt_dir": self.tilt_dir,
            "zoom_dir": self.zoom_dir,
            "converged": self.converged,
            "saliency_found": self.saliency_found,
        }
