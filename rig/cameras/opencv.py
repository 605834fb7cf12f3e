"""Cameras through OpenCV's VideoCapture: a device index (``0``), a V4L2 path
(``/dev/video0``), a stream URL (``rtsp://``, ``http://``...), a video file, or an
image-sequence pattern (``frames/img_%04d.png``).

Live sources buffer frames (V4L2 a few, a network stream as many as its socket
holds), so after a move the next frame out of the buffer was exposed while the
head was still swinging. ``grab(not_before=t)`` therefore drops what comes out
of a buffer (a read that returns at once), then drops the first frame the source
had to wait for if its exposure may have begun before ``t``, and keeps the next.

Recordings (files, image sequences) play on the rig's clock as if a camera had
filmed them live from the moment they were opened: frame k is exposed during
``[t0 + k/fps, t0 + (k+1)/fps)``, ``grab`` returns the newest complete frame
(stale ones are skipped, none is returned twice) and ``grab(not_before=t)`` the
first frame exposed at or after ``t``, sleeping on the clock until it is
complete. With a SimClock this is instant and exact; with the wall clock it is
real-time playback. A recording loops (``loop=True``) or ends with a CameraError.

A source that delivers no frame is reopened and retried ``retries`` times,
then CameraError says what to check; the next ``grab`` tries again, so a camera
that comes back (a replugged USB cable, a restarted stream) is picked up.
"""

from __future__ import annotations

import glob
import logging
import math
import re
from pathlib import Path

import cv2
import numpy as np

from rig.cameras.base import Camera, CameraError, NoFrame, camera_problem, check_frame, read_fresh, with_retries
from rig.clock import Clock, SimClock, WallClock
from validation.problems import BadInput, Problem

log = logging.getLogger(__name__)

URL_RE = re.compile(r"^[a-z][a-z0-9+.-]*://", re.IGNORECASE)
SEQUENCE_RE = re.compile(r"%0?\d*d")
DEFAULT_LIVE_FPS = 30.0
DEFAULT_SEQUENCE_FPS = 10.0


def _is_device_index(source: int | str) -> bool:
    return isinstance(source, int) or (isinstance(source, str) and source.isdigit())


def _is_live(source: int | str) -> bool:
    return _is_device_index(source) or bool(URL_RE.match(str(source))) or str(source).startswith("/dev/")


def _video_devices() -> str:
    return ", ".join(sorted(glob.glob("/dev/video*"))) or "none"


class OpenCVCamera(Camera):
    """One VideoCapture source behind the Camera interface.

    ``width``/``height``: asked of a live camera (BadInput if it delivers another
    size); recordings are resized to them. ``exposure`` is
    passed to CAP_PROP_EXPOSURE as is (V4L2: units of 100 µs) with auto
    exposure switched off; a backend that refuses it is logged. ``fps``: a live
    source's frame rate (default: what it reports, else 30) or a recording's
    playback rate (default: the file's, else 10 for image sequences).
    """

    def __init__(
        self,
        source: int | str,
        *,
        width: int | None = None,
        height: int | None = None,
        exposure: float | None = None,
        fps: float | None = None,
        clock: Clock | None = None,
        retries: int = 3,
        retry_wait: float = 0.5,
        loop: bool = True,
        api: int = cv2.CAP_ANY,
    ):
        self.source = int(source) if _is_device_index(source) else str(source)
        self.live = _is_live(self.source)
        self.clock = clock if clock is not None else WallClock()
        self.requested = (width, height)
        self.exposure, self.retries, self.retry_wait, self.loop, self.api = exposure, retries, retry_wait, loop, api
        self._check_parameters(fps)
        self._capture = self._open()
        self.fps = fps or self._reported_fps()
        self.frame_period = 1.0 / self.fps
        self._started = self.clock.now()  # a recording starts "playing" when opened
        self._base = 0  # recording: the playback index of the file's first frame in this pass
        self._file_position = 0  # recording: the next frame the capture will decode
        self._last_index = -1
        self._size = self._first_size()

    # -- the Camera interface ----------------------------------------------------------------

    @property
    def resolution(self) -> tuple[int, int]:
        return self._size

    def grab(self, not_before: float | None = None) -> np.ndarray:
        attempt = (lambda: self._grab_live(not_before)) if self.live else (lambda: self._grab_recorded(not_before))
        return with_retries(
            attempt,
            self._reopen,
            retries=self.retries,
            wait=self.retry_wait,
            clock=self.clock,
            what=f"camera {self.source!r}",
            advice=self._advice(),
        )

    def describe(self) -> dict[str, object]:
        return {
            **super().describe(),
            "source": self.source,
            "live": self.live,
            "fps": self.fps,
            "api": self._capture.getBackendName() if self._capture.isOpened() else None,
        }

    def close(self) -> None:
        self._capture.release()

    # -- opening ---------------------------------------------------------------------------

    def _check_parameters(self, fps: float | None) -> None:
        problems = []
        for key, value in (("width", self.requested[0]), ("height", self.requested[1]), ("fps", fps)):
            if value is not None and not value > 0:
                problems.append(Problem("camera", "must be a positive number", key=key, value=value))
        if (self.requested[0] is None) != (self.requested[1] is None):
            problems.append(
                Problem("camera", "give both width and height, or neither", key="width", value=self.requested[0])
            )
        if self.live and isinstance(self.clock, SimClock):
            problems.append(
                Problem(
                    "camera",
                    "a live camera runs on the wall clock, not a simulated one",
                    key="source",
                    value=self.source,
                )
            )
        if not self.live and not SEQUENCE_RE.search(self.source) and not Path(self.source).is_file():
            problems.append(
                Problem(
                    "camera",
                    "no such video file (a device is an index such as 0 or a "
                    "/dev/video path; a stream is a URL; an image sequence a pattern such as "
                    "frames/img_%04d.png)",
                    key="source",
                    value=self.source,
                )
            )
        if problems:
            raise BadInput(problems)

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(self.source, self.api)
        if not capture.isOpened():
            capture.release()
            raise camera_problem(self.source, f"OpenCV cannot open this source. {self._advice()}")
        if self.live:
            self._configure_live(capture)
        return capture

    def _configure_live(self, capture: cv2.VideoCapture) -> None:
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer stale frames where the backend honours it
        if self.requested[0] is not None:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.requested[0])
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.requested[1])
        if self.exposure is not None:
            manual = capture.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual, 3 = aperture priority
            if not (manual and capture.set(cv2.CAP_PROP_EXPOSURE, self.exposure)):
                log.warning(
                    "camera %r (%s) does not take an exposure setting; it keeps its own",
                    self.source,
                    capture.getBackendName(),
                )

    def _reported_fps(self) -> float:
        reported = self._capture.get(cv2.CAP_PROP_FPS)
        if reported and reported > 0 and math.isfinite(reported):
            return float(reported)
        return DEFAULT_LIVE_FPS if self.live else DEFAULT_SEQUENCE_FPS

    def _first_size(self) -> tuple[int, int]:
        if not self.live and self.requested[0] is not None:
            return self.requested[0], self.requested[1]
        if not self.live:
            return (int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        frame = self.grab()
        height, width = frame.shape[:2]
        if self.requested[0] is not None and (width, height) != self.requested:
            self.close()
            raise camera_problem(
                self.source,
                f"the camera delivers {width}x{height}, not the "
                f"{self.requested[0]}x{self.requested[1]} asked for: use a size it supports "
                "(v4l2-ctl --list-formats-ext) or leave width and height out",
                key="width",
            )
        return width, height

    def _reopen(self) -> None:
        """Reconnect; a recording starts again from its first frame."""
        self._capture.release()
        try:
            self._capture = self._open()
        except BadInput as error:
            raise NoFrame("OpenCV cannot reopen it") from error
        self._base += self._file_position
        self._file_position = 0

    def _advice(self) -> str:
        if _is_device_index(self.source) or str(self.source).startswith("/dev/"):
            return f"Check the USB cable and that no other program uses the camera (video devices: {_video_devices()})."
        if self.live:
            return "Check the URL, the network and that the stream is running."
        return "Check that the file (or the first file of the sequence) exists and is readable."

    # -- reading -----------------------------------------------------------------------------

    def _read(self) -> np.ndarray:
        ok, frame = self._capture.read()
        if not ok or frame is None:
            raise NoFrame("the capture returned no frame")
        return check_frame(frame, f"camera {self.source!r}")

    def _grab_live(self, not_before: float | None) -> np.ndarray:
        return read_fresh(self._read, lambda frame: None, self.clock, not_before, self.frame_period)

    def _grab_recorded(self, not_before: float | None) -> np.ndarray:
        index = self._playback_index(not_before)
        self.clock.sleep(self._started + (index + 1) * self.frame_period - self.clock.now())
        frame = self._frame_at(index)
        self._last_index = index
        if self.requested[0] is not None and frame.shape[1::-1] != self.requested:
            frame = cv2.resize(frame, self.requested, interpolation=cv2.INTER_AREA)
        return frame

    def _playback_index(self, not_before: float | None) -> int:
        """The newest frame complete by now, but never one already returned, nor
        one exposed before ``not_before``."""
        newest = math.floor((self.clock.now() - self._started) * self.fps + 1e-9) - 1
        earliest = self._last_index + 1
        if not_before is not None:
            earliest = max(earliest, math.ceil((not_before - self._started) * self.fps - 1e-9))
        return max(newest, earliest)

    def _frame_at(self, index: int) -> np.ndarray:
        """Decode up to playback frame ``index``; at the end of the file start it
        again (``loop``), with the playback index running on."""
        while True:
            wanted = index - self._base
            while self._file_position < wanted and self._capture.grab():
                self._file_position += 1
            ok, frame = (False, None) if self._file_position < wanted else self._capture.read()
            if ok and frame is not None:
                self._file_position += 1
                return check_frame(frame, f"camera {self.source!r}")
            if self._file_position == 0:
                raise NoFrame("it has no readable frame")
            if not self.loop:
                raise CameraError(
                    f"the recording {self.source!r} ended after {self._file_position} frames "
                    "(open it with loop=True to play it again)"
                )
            self._reopen()
