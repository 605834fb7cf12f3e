"""The rig: a camera, a gimbal and a zoom moved together on one clock.

``move_to`` returns once the motors have stopped, and ``frame`` only ever
returns a frame exposed after that moment, whatever the camera buffered
while the head was swinging.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rig.cameras import Camera, check_frame
from rig.clock import Clock
from rig.gimbals.base import Gimbal


class Zoom(Protocol):
    level: int

    pixels: str  # what ``crop`` keeps: "native-crop" (digital zoom) or "optical" (the camera's full frame)

    def set_level(self, level: int) -> None: ...
    def apply(self, frame: np.ndarray) -> np.ndarray: ...
    def crop(self, frame: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Pose:
    pan: float
    tilt: float
    zoom: int


class Rig:
    def __init__(self, camera: Camera, gimbal: Gimbal, zoom: Zoom, clock: Clock):
        self.camera, self.gimbal, self.zoom, self.clock = camera, gimbal, zoom, clock
        self._settled_at = clock.now()
        self._last_raw: np.ndarray | None = None

    def pose(self) -> Pose:
        pan, tilt = self.gimbal.position()
        return Pose(pan, tilt, self.zoom.level)

    def move_to(self, pan: float, tilt: float, zoom_level: int) -> Pose:
        self.zoom.set_level(zoom_level)
        self.gimbal.move_to(pan, tilt)
        self._settled_at = self.clock.now()
        return self.pose()

    def frame(self) -> np.ndarray:
        """What the policy sees: the zoom level's view at the sensor's size."""
        raw = check_frame(self.camera.grab(not_before=self._settled_at), type(self.camera).__name__)
        self._last_raw = raw
        return self.zoom.apply(raw)

    def last_view_pixels(self) -> np.ndarray:
        """The last frame's view at the camera's own pixels (no upsampling):
        what a saved image holds by default."""
        if self._last_raw is None:
            raise RuntimeError("no frame taken yet")
        return self.zoom.crop(self._last_raw)

    def close(self) -> None:
        try:
            self.camera.close()
        finally:
            self.gimbal.close()
