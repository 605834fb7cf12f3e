"""Cameras: the interface the rig grabs frames through (``base.py``) and the
real backends, OpenCV ``VideoCapture`` (``opencv.py``) and FLIR Spinnaker
(``spinnaker.py``, PySpin optional: imported only when a camera is made).
The simulated camera is ``rig.sim.devices.SimCamera``."""

from rig.cameras.base import Camera, CameraError, check_frame

__all__ = ["Camera", "CameraError", "check_frame"]
