"""The camera interface: grab one BGR frame (SPEC §2: uint8, H×W×3).

``grab(not_before=t)`` must return a frame whose exposure started at or after
``t`` on the rig's clock: after a move the rig passes the time the motors
stopped, so a frame exposed while the camera was still swinging is never used.
"""

from __future__ import annotations

import abc

import numpy as np


class CameraError(RuntimeError):
    """No usable frame could be had (after the backend's bounded retries)."""


class Camera(abc.ABC):
    @property
    @abc.abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) of the frames ``grab`` returns."""

    @abc.abstractmethod
    def grab(self, not_before: float | None = None) -> np.ndarray:
        """One BGR uint8 frame exposed no earlier than ``not_before``."""

    def describe(self) -> dict[str, object]:
        width, height = self.resolution
        return {"backend": type(self).__name__, "width": width, "height": height}

    def close(self) -> None:
        """Release the device; the default has nothing to release."""

    def __enter__(self) -> "Camera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_frame(frame: np.ndarray, source: str) -> np.ndarray:
    """Enforce the frame contract at the rig boundary."""
    if frame is None or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        shape = None if frame is None else (frame.shape, frame.dtype)
        raise CameraError(f"{source}: expected a uint8 H×W×3 BGR frame, got {shape}")
    return frame
