"""The gimbal interface: move to a pan/tilt in degrees, report where it is.

Every backend (simulated, GRBL, the project's own sketch) inherits the
host-side soft limits here, whatever its firmware does: a move outside the
site's limits is refused before anything is sent to the motors.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass


class GimbalError(RuntimeError):
    """The gimbal could not do what was asked (fault, alarm, lost link)."""


class GimbalGone(GimbalError):
    """The gimbal's port went away and did not come back within the driver's
    reconnect window (the board unplugged for good, its power off): trying the
    same plant again at once would only wait as long again. The next command
    tries to reconnect once more."""


class LimitError(GimbalError, ValueError):
    """A target outside the soft limits; nothing was moved."""


@dataclass(frozen=True)
class GimbalLimits:
    pan_min: float = -90.0
    pan_max: float = 90.0
    tilt_min: float = -80.0
    tilt_max: float = 20.0

    def contains(self, pan: float, tilt: float) -> bool:
        return self.pan_min <= pan <= self.pan_max and self.tilt_min <= tilt <= self.tilt_max

    def check(self, pan: float, tilt: float) -> None:
        if not self.contains(pan, tilt):
            raise LimitError(
                f"target pan={pan:.3f}°, tilt={tilt:.3f}° is outside the soft limits "
                f"pan [{self.pan_min}, {self.pan_max}]°, tilt [{self.tilt_min}, {self.tilt_max}]°"
            )

    def clamp(self, pan: float, tilt: float) -> tuple[float, float]:
        return (min(max(pan, self.pan_min), self.pan_max), min(max(tilt, self.tilt_min), self.tilt_max))


@dataclass(frozen=True)
class StepSize:
    """Degrees per motor step on each axis (the thesis rig: 0.107° pan, 0.057° tilt)."""

    pan: float = 0.107
    tilt: float = 0.057

    def quantise(self, pan: float, tilt: float) -> tuple[float, float]:
        return round(pan / self.pan) * self.pan, round(tilt / self.tilt) * self.tilt


class Gimbal(abc.ABC):
    """A pan-tilt head. ``move_to`` returns only once the motors have stopped."""

    limits: GimbalLimits
    steps: StepSize

    def __init__(self, limits: GimbalLimits, steps: StepSize):
        self.limits = limits
        self.steps = steps

    def move_to(self, pan: float, tilt: float) -> tuple[float, float]:
        """Move to (pan, tilt) degrees, wait until idle, return the reached position."""
        self.limits.check(pan, tilt)
        self._move_to(pan, tilt)
        self.wait_until_idle()
        return self.position()

    def home(self) -> tuple[float, float]:
        """Go to the origin (0°, 0°) clamped into the limits."""
        return self.move_to(*self.limits.clamp(0.0, 0.0))

    @abc.abstractmethod
    def _move_to(self, pan: float, tilt: float) -> None:
        """Start a move to a target already inside the limits."""

    @abc.abstractmethod
    def wait_until_idle(self, timeout: float | None = None) -> None:
        """Block until the motors have stopped; raise GimbalError on a fault."""

    @abc.abstractmethod
    def position(self) -> tuple[float, float]:
        """The current (pan, tilt) in degrees, as the firmware reports it."""

    def describe(self) -> dict[str, object]:
        """What ``selfcam rig check`` prints: backend, firmware, state, position."""
        pan, tilt = self.position()
        return {"backend": type(self).__name__, "pan": pan, "tilt": tilt}

    def close(self) -> None:  # noqa: B027  (optional: a gimbal with no port needs no close)
        """Release the port; the default has nothing to release."""

    def __enter__(self) -> Gimbal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
