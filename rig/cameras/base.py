"""The camera interface: grab one BGR frame (uint8, H×W×3; docs/conventions.md,
Frames), and what the real backends share: reading a fresh frame from a
buffered live source and retrying a source that delivers none.

``grab(not_before=t)`` must return a frame whose exposure started at or after
``t`` on the rig's clock: after a move the rig passes the time the motors
stopped, so a frame exposed while the camera was still swinging is never used.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from rig.clock import Clock
from validation.problems import BadInput, Problem

T = TypeVar("T")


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

    def close(self) -> None:  # noqa: B027  (optional: a camera with nothing to release needs no close)
        """Release the device; the default has nothing to release."""

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_frame(frame: np.ndarray, source: str) -> np.ndarray:
    """Enforce the frame contract at the rig boundary."""
    if frame is None or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        shape = None if frame is None else (frame.shape, frame.dtype)
        raise CameraError(f"{source}: expected a uint8 H×W×3 BGR frame, got {shape}")
    return frame


class NoFrame(Exception):
    """One attempt to read a frame failed; retried before it becomes a CameraError."""


def camera_problem(source: object, message: str, key: str = "source") -> BadInput:
    return BadInput([Problem("camera", message, key=key, value=source)])


def read_fresh(
    read: Callable[[], T],
    discard: Callable[[T], None],
    clock: Clock,
    not_before: float | None,
    frame_period: float,
    drain_limit: float = 10.0,
) -> T:
    """Read from a buffered live source until a frame exposed at or after ``not_before``.

    A read that returns in under half a frame period came out of a buffer: its
    exposure time is unknown, so it is dropped. A read that had to wait, and
    began at ``s``, delivers a frame whose exposure began after ``s - frame_period``:
    kept if that is no earlier than ``not_before``, else the next one is taken.
    After ``drain_limit`` seconds of reading, every buffer has been emptied and
    the next frame is kept whatever its timing.
    """
    if not_before is None:
        return read()
    clock.sleep(not_before - clock.now())
    give_up = clock.now() + drain_limit
    while True:
        started = clock.now()
        frame = read()
        waited = clock.now() - started >= 0.5 * frame_period
        if (waited and started - frame_period >= not_before) or clock.now() >= give_up:
            return frame
        discard(frame)


def with_retries(
    attempt: Callable[[], T],
    reconnect: Callable[[], None],
    *,
    retries: int,
    wait: float,
    clock: Clock,
    what: str,
    advice: str,
) -> T:
    """``attempt()``; on NoFrame reconnect and try again, ``retries`` times at most."""
    failures: list[str] = []
    for attempt_number in range(retries + 1):
        try:
            return attempt()
        except NoFrame as error:
            failures.append(str(error))
        if attempt_number < retries:
            clock.sleep(wait)
            try:
                reconnect()
            except NoFrame as error:
                failures.append(str(error))
    raise CameraError(
        f"{what} delivered no frame in {retries + 1} attempts, reopening it between them "
        f"({'; '.join(dict.fromkeys(failures))}). {advice}"
    )
