"""Simulated backends of the rig interfaces, on a simulated clock.

SimGimbal quantises to motor steps, enforces limits (inherited) and moves with
trapezoidal speed profiles, so a move takes a realistic time that the
simulated clock advances instantly. SimCamera renders the World at the
gimbal's current pose and zoom, never exposing before ``not_before``. A
SimLamp on the gimbal's board output lights the bench: a camera that is given
one sees the bench as at night while it is off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.cameras import Camera
from rig.clock import SimClock
from rig.gimbals.base import Gimbal, GimbalLimits, StepSize
from rig.sim.world import SubjectTruth, View, World
from rig.zoom import check_level


@dataclass(frozen=True)
class AxisMotion:
    max_speed: float = 40.0  # degrees per second
    acceleration: float = 80.0  # degrees per second squared

    def duration(self, distance: float) -> float:
        """Time of a trapezoidal (or, for short moves, triangular) profile."""
        d = abs(distance)
        ramp = self.max_speed**2 / self.acceleration  # distance spent accelerating + braking
        if d <= ramp:
            return 2.0 * math.sqrt(d / self.acceleration)
        return d / self.max_speed + self.max_speed / self.acceleration

    def travelled(self, distance: float, t: float) -> float:
        """Signed distance covered ``t`` seconds into a move of ``distance``."""
        d, total = abs(distance), self.duration(distance)
        if t >= total:
            return distance
        peak = min(self.max_speed, math.sqrt(d * self.acceleration))
        ramp_time = peak / self.acceleration
        if t < ramp_time:
            covered = 0.5 * self.acceleration * t**2
        elif t < total - ramp_time:
            covered = 0.5 * self.acceleration * ramp_time**2 + peak * (t - ramp_time)
        else:
            left = total - t
            covered = d - 0.5 * self.acceleration * left**2
        return math.copysign(covered, distance)


DARK_GAIN = 0.03  # what is left of the bench's light with the lamp off (a dark room at night)


@dataclass
class SimLamp:
    """The bench lamp. ``working=False`` is a lamp that does not light when
    switched on (a blown bulb, a relay wired to nothing)."""

    on: bool = False
    working: bool = True

    @property
    def lit(self) -> bool:
        return self.on and self.working


class SimGimbal(Gimbal):
    def __init__(
        self,
        clock: SimClock,
        limits: GimbalLimits = GimbalLimits(),
        steps: StepSize = StepSize(),
        pan: AxisMotion = AxisMotion(),
        tilt: AxisMotion = AxisMotion(),
        start: tuple[float, float] = (0.0, 0.0),
        lamp: SimLamp | None = None,
    ):
        super().__init__(limits, steps)
        self.clock = clock
        self.lamp = lamp if lamp is not None else SimLamp()  # on the board's output, as on the real boards
        self.motion = (pan, tilt)
        self._origin = steps.quantise(*start)
        self._target = self._origin
        self._started = clock.now()
        self.moves = 0

    def _move_to(self, pan: float, tilt: float) -> None:
        self._origin = self.position()
        self._target = self.steps.quantise(pan, tilt)
        self._started = self.clock.now()
        self.moves += 1

    def _finish_time(self) -> float:
        return self._started + max(m.duration(b - a) for m, a, b in zip(self.motion, self._origin, self._target))

    def is_moving(self) -> bool:
        return self.clock.now() < self._finish_time()

    def wait_until_idle(self, timeout: float | None = None) -> None:
        self.clock.sleep(self._finish_time() - self.clock.now())

    def position(self) -> tuple[float, float]:
        t = self.clock.now() - self._started
        pan, tilt = (a + m.travelled(b - a, t) for m, a, b in zip(self.motion, self._origin, self._target))
        return self.steps.quantise(pan, tilt)

    def switch_lamp(self, on: bool) -> None:
        self.lamp.on = on

    def describe(self) -> dict[str, object]:
        return {**super().describe(), "firmware": "simulated", "state": "Run" if self.is_moving() else "Idle"}


class SimZoom:
    """The simulated camera renders each level exactly, as an optical zoom would;
    ``apply`` and ``crop`` therefore leave frames as they are."""

    pixels = "optical"

    def __init__(self, level: int = 0):
        self.level = check_level(level)

    def set_level(self, level: int) -> None:
        self.level = check_level(level)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        return frame

    def crop(self, frame: np.ndarray) -> np.ndarray:
        return frame


class SimCamera(Camera):
    def __init__(
        self,
        world: World,
        gimbal: SimGimbal,
        zoom: SimZoom,
        clock: SimClock,
        width: int = 1920,
        height: int = 1080,
        day: int = 0,
        seed: int = 0,
        fps: float = 30.0,
        lamp: SimLamp | None = None,
    ):
        self.world, self.gimbal, self.zoom, self.clock = world, gimbal, zoom, clock
        self.lamp = lamp  # None: the bench is lit whatever selfcam switches
        self.width, self.height = width, height
        self.day = day
        self.seed = seed
        self.frame_period = 1.0 / fps
        self.frames = 0

    @property
    def resolution(self) -> tuple[int, int]:
        return self.width, self.height

    def view(self) -> View:
        pan, tilt = self.gimbal.position()
        return View(pan, tilt, self.zoom.level, self.width, self.height)

    def grab(self, not_before: float | None = None) -> np.ndarray:
        if not_before is not None:
            self.clock.sleep(not_before - self.clock.now())
        self.clock.sleep(self.frame_period)  # the exposure and read-out
        rng = np.random.default_rng([self.seed, self.frames])
        self.frames += 1
        frame = self.world.render(self.view(), self.day, rng)
        if self.lamp is not None and not self.lamp.lit:
            frame = (frame.astype(np.float32) * DARK_GAIN).astype(np.uint8)
        return frame

    def truth(self, subject_id: str) -> SubjectTruth:
        """Where the subject is in the current view (simulation only)."""
        return self.world.truth(self.view(), self.day, subject_id)

    def describe(self) -> dict[str, object]:
        return {**super().describe(), "world_seed": self.world.seed, "day": self.day}
