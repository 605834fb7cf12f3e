"""FLIR (Point Grey) cameras through the Spinnaker SDK's PySpin, e.g. the thesis
rig's Flea3 FL3-U3-32S2C-CS in 1920x1080.

PySpin is optional: it ships as a wheel inside FLIR's Spinnaker SDK download,
not on PyPI (the PyPI project called ``pyspin`` is an unrelated terminal
spinner). This module imports without it; constructing a SpinnakerCamera
without it raises BadInput saying how to install it.

The stream is set to NewestOnly buffer handling, so at most one frame waits in
the host buffer; after a move ``grab(not_before=t)`` still drops that one (and,
if need be, the frame that was exposing at ``t``), as ``rig.cameras.base.read_fresh``
explains. Each image's pixels are converted to BGR8 and copied into a numpy
array before the image is released back to the SDK.
"""

from __future__ import annotations

import importlib
import logging
from types import ModuleType

import numpy as np

from rig.cameras.base import Camera, NoFrame, camera_problem, check_frame, read_fresh, with_retries
from rig.clock import Clock, WallClock
from validation.problems import BadInput

log = logging.getLogger(__name__)

INSTALL_HELP = (
    "the FLIR Spinnaker backend needs PySpin, which is not installed. Download the Spinnaker SDK for your "
    "OS from https://www.teledynevisionsolutions.com (Spinnaker SDK), install it, then install the "
    "spinnaker_python wheel that comes with it into this environment, e.g. "
    "`.venv/bin/pip install spinnaker_python-4.*-cp311-*.whl` (pick the wheel matching this Python). "
    "Do not `pip install pyspin`: that PyPI name is an unrelated package. Or use an OpenCV camera instead"
)
DEFAULT_FPS = 60.0  # the Flea3's rate; used only to tell buffered frames from fresh ones


def import_pyspin() -> ModuleType:
    """PySpin, or BadInput explaining how to get it."""
    try:
        return importlib.import_module("PySpin")
    except ImportError as error:
        raise camera_problem("spinnaker", INSTALL_HELP, key="backend") from error


class SpinnakerCamera(Camera):
    """The first FLIR camera found, or the one with serial number ``serial``.

    ``width``/``height`` in pixels (the Flea3 mode the thesis used: 1920x1080),
    ``exposure_us`` in microseconds and ``gain_db`` in dB switch the camera's
    automatic exposure/gain off; left out, the camera's own settings stay.
    ``timeout_ms`` bounds each wait for an image.
    """

    def __init__(
        self,
        serial: str | None = None,
        *,
        width: int | None = None,
        height: int | None = None,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        fps: float | None = None,
        timeout_ms: int = 1000,
        retries: int = 3,
        retry_wait: float = 0.5,
        clock: Clock | None = None,
    ):
        self.spin = import_pyspin()
        self.serial = serial
        self.width, self.height = width, height
        self.exposure_us, self.gain_db = exposure_us, gain_db
        self.timeout_ms, self.retries, self.retry_wait = timeout_ms, retries, retry_wait
        self.clock = clock if clock is not None else WallClock()
        self._system = self.spin.System.GetInstance()
        self._cameras = None
        self._camera = None
        self._processor = None
        try:
            self._start()
        except self.spin.SpinnakerException as error:
            self.close()
            raise camera_problem(
                serial or "first camera", f"Spinnaker could not start the camera: {error}", key="serial"
            ) from error
        except BaseException:
            self.close()
            raise
        self.fps = fps or self._resulting_frame_rate()
        self._size = (int(self._camera.Width.GetValue()), int(self._camera.Height.GetValue()))

    # -- the Camera interface ----------------------------------------------------------------

    @property
    def resolution(self) -> tuple[int, int]:
        return self._size

    def grab(self, not_before: float | None = None) -> np.ndarray:
        def attempt() -> np.ndarray:
            return read_fresh(self._next_frame, lambda frame: None, self.clock, not_before, 1.0 / self.fps)

        return with_retries(
            attempt,
            self._restart,
            retries=self.retries,
            wait=self.retry_wait,
            clock=self.clock,
            what=f"FLIR camera {self.serial or '(first found)'}",
            advice="Check the USB 3 cable and port, and that SpinView can see the camera.",
        )

    def describe(self) -> dict[str, object]:
        return {
            **super().describe(),
            "serial": self._serial_number(),
            "fps": self.fps,
            "exposure_us": self.exposure_us,
            "gain_db": self.gain_db,
        }

    def close(self) -> None:
        self._stop()
        if self._cameras is not None:
            self._cameras.Clear()
            self._cameras = None
        if self._system is not None:
            self._system.ReleaseInstance()
            self._system = None

    # -- starting and stopping -------------------------------------------------------------

    def _start(self) -> None:
        self._cameras = self._system.GetCameras()
        if self._cameras.GetSize() == 0:
            raise camera_problem(
                "spinnaker",
                "no FLIR camera found: check the USB 3 cable, and that SpinView sees the camera",
                key="serial",
            )
        self._camera = self._cameras.GetBySerial(self.serial) if self.serial else self._cameras.GetByIndex(0)
        if self._camera is None or not self._camera.IsValid():
            found = [
                self._cameras.GetByIndex(i).TLDevice.DeviceSerialNumber.GetValue()
                for i in range(self._cameras.GetSize())
            ]
            raise camera_problem(self.serial, f"no FLIR camera with this serial number; found: {found}", key="serial")
        self._camera.Init()
        self._configure()
        self._camera.BeginAcquisition()

    def _configure(self) -> None:
        spin, camera = self.spin, self._camera
        stream = camera.GetTLStreamNodeMap()
        handling = spin.CEnumerationPtr(stream.GetNode("StreamBufferHandlingMode"))
        handling.SetIntValue(handling.GetEntryByName("NewestOnly").GetValue())
        camera.AcquisitionMode.SetValue(spin.AcquisitionMode_Continuous)
        if self.width is not None:
            camera.Width.SetValue(int(self.width))
            camera.Height.SetValue(int(self.height))
        if self.exposure_us is not None:
            camera.ExposureAuto.SetValue(spin.ExposureAuto_Off)
            camera.ExposureTime.SetValue(float(self.exposure_us))
        if self.gain_db is not None:
            camera.GainAuto.SetValue(spin.GainAuto_Off)
            camera.Gain.SetValue(float(self.gain_db))

    def _stop(self) -> None:
        if self._camera is None:
            return
        try:
            if self._camera.IsStreaming():
                self._camera.EndAcquisition()
            self._camera.DeInit()
        except self.spin.SpinnakerException as error:
            log.warning("stopping the FLIR camera: %s", error)
        self._camera = None  # drop the reference before the list is cleared, as the SDK requires

    def _restart(self) -> None:
        """Reconnect: a camera that was unplugged comes back as a new device."""
        self._stop()
        if self._cameras is not None:
            self._cameras.Clear()
        try:
            self._start()
        except (self.spin.SpinnakerException, BadInput) as error:
            raise NoFrame(f"cannot restart it: {error}") from error

    def _resulting_frame_rate(self) -> float:
        try:
            return float(self._camera.AcquisitionResultingFrameRate.GetValue())
        except (self.spin.SpinnakerException, AttributeError):
            return DEFAULT_FPS

    def _serial_number(self) -> str | None:
        try:
            return self._camera.TLDevice.DeviceSerialNumber.GetValue()
        except (self.spin.SpinnakerException, AttributeError):
            return self.serial

    # -- reading ---------------------------------------------------------------------------

    def _next_frame(self) -> np.ndarray:
        try:
            image = self._camera.GetNextImage(self.timeout_ms)
        except self.spin.SpinnakerException as error:
            raise NoFrame(f"no image within {self.timeout_ms} ms: {error}") from error
        try:
            if image.IsIncomplete():
                raise NoFrame(f"incomplete image (status {image.GetImageStatus()})")
            pixels = self._to_bgr(image)
        finally:
            image.Release()  # give the buffer back; ``pixels`` is our own copy
        return check_frame(pixels, "FLIR camera")

    def _to_bgr(self, image) -> np.ndarray:
        """Debayer or convert to BGR8 on the host, and copy out of the SDK's buffer."""
        spin = self.spin
        if hasattr(spin, "ImageProcessor"):  # Spinnaker 3 and later
            if self._processor is None:
                self._processor = spin.ImageProcessor()
                self._processor.SetColorProcessing(spin.SPINNAKER_COLOR_PROCESSING_ALGORITHM_HQ_LINEAR)
            converted = self._processor.Convert(image, spin.PixelFormat_BGR8)
        else:  # Spinnaker 2
            converted = image.Convert(spin.PixelFormat_BGR8, spin.HQ_LINEAR)
        return np.array(converted.GetNDArray(), dtype=np.uint8, copy=True)
