"""Fault injection: camera and gimbal wrappers that fail the way real devices do,
for the fault tests and the soak (``bench.soak``); nothing shipped uses them.

Each wraps any Camera or Gimbal (the simulated ones in the tests) and follows
a plan of faults keyed by the wrapper's call count:

- ``dropout``: the next ``calls`` calls fail, then the device works again
  (a frame lost on the USB bus, a serial reply that never came).
- ``unplug``: the device is gone for ``seconds`` of the rig's clock; every
  call until then fails, and the first call after it reconnects (as the real
  backends do: OpenCVCamera reopens its source, the GRBL and sketch drivers
  reopen the port) and works. Longer than a night's retries, it makes the
  night skip the plant; forever (``math.inf``) it is a dead device.
- ``bad_frame`` (camera): one frame comes back truncated (the rig's frame
  check turns it into a CameraError).
- ``alarm`` (gimbal): one move ends in a firmware alarm.

Every fault that fires is logged in ``fired`` so a test can check that the
night recorded each one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rig.cameras import Camera, CameraError
from rig.clock import Clock
from rig.gimbals.base import Gimbal, GimbalError

KINDS = {"camera": ("dropout", "unplug", "bad_frame"), "gimbal": ("dropout", "unplug", "alarm")}


@dataclass(frozen=True)
class Fault:
    kind: str
    at_call: int  # the wrapper's call number (1-based) at which it strikes
    calls: int = 1  # dropout: how many calls fail
    seconds: float = 0.0  # unplug: how long the device stays gone, on the rig's clock


@dataclass(frozen=True)
class Fired:
    device: str
    kind: str
    call: int
    time: float
    message: str


@dataclass
class FaultPlan:
    """The faults one device will suffer, and what has fired so far."""

    device: str  # "camera" or "gimbal"
    faults: list[Fault] = field(default_factory=list)
    calls: int = 0
    fired: list[Fired] = field(default_factory=list)
    reconnects: int = 0
    _failing_calls: int = 0
    _gone_until: float | None = None

    def __post_init__(self) -> None:
        for fault in self.faults:
            if fault.kind not in KINDS[self.device]:
                raise ValueError(f"{self.device} faults are {', '.join(KINDS[self.device])}, not {fault.kind!r}")

    def next_call(self, clock: Clock) -> str:
        """Count a call; return the fault it suffers ("" = none), raising for outages."""
        self.calls += 1
        now = clock.now()
        if self._gone_until is not None:
            if now < self._gone_until:
                return self._fail("unplug", now, f"{self.device} is unplugged (no device on the port)")
            self._gone_until = None
            self.reconnects += 1
        if self._failing_calls > 0:
            self._failing_calls -= 1
            return self._fail("dropout", now, f"{self.device} did not answer")
        for fault in self.faults:
            if fault.at_call == self.calls:
                return self._strike(fault, now)
        return ""

    def _strike(self, fault: Fault, now: float) -> str:
        if fault.kind == "dropout":
            self._failing_calls = fault.calls - 1
            return self._fail("dropout", now, f"{self.device} did not answer")
        if fault.kind == "unplug":
            self._gone_until = now + fault.seconds
            return self._fail(
                "unplug",
                now,
                f"{self.device} was unplugged"
                + (" for good" if math.isinf(fault.seconds) else f" for {fault.seconds:g} s"),
            )
        self.fired.append(Fired(self.device, fault.kind, self.calls, now, fault.kind))
        return fault.kind

    def _fail(self, kind: str, now: float, message: str) -> str:
        self.fired.append(Fired(self.device, kind, self.calls, now, message))
        error = CameraError if self.device == "camera" else GimbalError
        raise error(f"injected {kind}: {message} (call {self.calls})")


class FaultyCamera(Camera):
    def __init__(self, inner: Camera, clock: Clock, plan: FaultPlan):
        self.inner, self.clock, self.plan = inner, clock, plan

    @property
    def resolution(self) -> tuple[int, int]:
        return self.inner.resolution

    def grab(self, not_before: float | None = None) -> np.ndarray:
        fault = self.plan.next_call(self.clock)
        frame = self.inner.grab(not_before)
        if fault == "bad_frame":
            return frame[: frame.shape[0] // 2, :, 0]  # half a frame, one channel: a torn USB transfer
        return frame

    def truth(self, subject_id: str):
        """The simulator's truth, when the wrapped camera is simulated."""
        return self.inner.truth(subject_id)

    def describe(self) -> dict[str, object]:
        return {**self.inner.describe(), "faults": len(self.plan.faults)}

    def close(self) -> None:
        self.inner.close()


class FaultyGimbal(Gimbal):
    def __init__(self, inner: Gimbal, clock: Clock, plan: FaultPlan):
        super().__init__(inner.limits, inner.steps)
        self.inner, self.clock, self.plan = inner, clock, plan

    def move_to(self, pan: float, tilt: float) -> tuple[float, float]:
        self.limits.check(pan, tilt)
        fault = self.plan.next_call(self.clock)
        if fault == "alarm":
            raise GimbalError(f"injected alarm: ALARM:1 hard limit triggered (call {self.plan.calls})")
        return self.inner.move_to(pan, tilt)

    def _move_to(self, pan: float, tilt: float) -> None:
        self.inner._move_to(pan, tilt)

    def wait_until_idle(self, timeout: float | None = None) -> None:
        self.inner.wait_until_idle(timeout)

    def position(self) -> tuple[float, float]:
        return self.inner.position()

    def describe(self) -> dict[str, object]:
        return {**self.inner.describe(), "faults": len(self.plan.faults)}

    def close(self) -> None:
        self.inner.close()
