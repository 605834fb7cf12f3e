"""Camera calibration: intrinsics K (and distortion) of a rig, and the
conversion of a policy's pixel offset into a gimbal target (thesis 5.1).

Three conversions are offered and compared in the docs:

* ``ray`` (default): exact for a pan-tilt head. The pixel is undistorted, its
  ray is rotated into the world with the current pan/tilt and the head is
  pointed along it. This stays exact when the camera is tilted, where panning
  moves the image along a curve rather than a line.
* ``atan``: ``pan += atan(x_px / fx)``, ``tilt += atan(y_px / fy)``,
  on the raw offset; exact only at tilt 0 without lens distortion.
* ``thesis``: ``pan += x_px · degrees_per_pixel`` (the thesis's method).

A frame at zoom level n is seen with focal length f·/(1 − n/20) (rig/zoom.py).
Frames of another size than the calibration's are accepted only when they keep
its aspect ratio (a binned or scaled mode of the same sensor); any other size
is a different sensor window and needs its own calibration.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rig import zoom
from rig.calibration import geometry
from rig.files import atomic_write_text
from validation.problems import BadInput, Problem, ProblemList, bad_input

METHODS = ("ray", "atan", "thesis")


class CalibrationMismatch(BadInput):
    """A calibration that cannot serve the frames or the conversion asked of
    it. Bad input, not a failure of one plant: the CLI prints it and exits 2."""


@dataclass(frozen=True)
class Calibration:
    K: np.ndarray
    image_size: tuple[int, int]  # (width, height) the calibration was made at
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    degrees_per_pixel: tuple[float, float] | None = None  # thesis method, per axis
    rms: float | None = None
    rig_id: str = "unknown"
    date: str = ""
    extra: dict = field(default_factory=dict)  # per-view residuals etc., kept verbatim
    source: str = field(default="", compare=False)  # the file it was loaded from, for messages

    @property
    def id(self) -> str:
        return f"{self.rig_id}@{self.date}" if self.date else self.rig_id

    @classmethod
    def ideal(cls, width: int, height: int, focal_px: float, rig_id: str = "sim") -> Calibration:
        """A distortion-free pinhole with the principal point at the image centre."""
        K = np.array([[focal_px, 0.0, width / 2.0], [0.0, focal_px, height / 2.0], [0.0, 0.0, 1.0]])
        dpp = math.degrees(math.atan(1.0 / focal_px))
        return cls(
            K=K,
            image_size=(width, height),
            degrees_per_pixel=(dpp, dpp),
            rig_id=rig_id,
            date=dt.date.today().isoformat(),
        )

    def check_resolution(self, width: int, height: int) -> None:
        """Raise CalibrationMismatch unless frames of ``width``×``height`` keep
        the calibrated aspect ratio (call it once when a run starts)."""
        cal_w, cal_h = self.image_size
        sx, sy = width / cal_w, height / cal_h
        if abs(sx - sy) > 0.01 * max(sx, sy):
            source = self.source or f"calibration {self.id}"
            raise CalibrationMismatch(
                [
                    Problem(
                        str(source),
                        f"was made at {cal_w}×{cal_h} but the camera gives {width}×{height} frames, another "
                        f"aspect ratio (a different sensor window): set the camera back to {cal_w}×{cal_h} or "
                        f"recalibrate at {width}×{height} with `selfcam calibrate --site SITE.toml`",
                        key="image_size",
                        value=[cal_w, cal_h],
                    )
                ]
            )

    def camera_matrix(self, width: int, height: int, zoom_level: int = 0) -> np.ndarray:
        """K for frames of ``width``×``height`` at a zoom level. Frames must keep
        the calibrated aspect ratio (a different resolution of the same sensor)."""
        self.check_resolution(width, height)
        cal_w, cal_h = self.image_size
        sx, sy = width / cal_w, height / cal_h
        scale = zoom.focal_scale(zoom_level)
        K = self.K.copy()
        K[0, 0] *= sx * scale
        K[1, 1] *= sy * scale
        # Zooming is about the image centre, which carries the principal point with it.
        K[0, 2] = width / 2 + (self.K[0, 2] * sx - width / 2) * scale
        K[1, 2] = height / 2 + (self.K[1, 2] * sy - height / 2) * scale
        return K

    def offset_to_target(
        self,
        dx: float,
        dy: float,
        *,
        width: int,
        height: int,
        zoom_level: int,
        pan: float,
        tilt: float,
        method: str = "ray",
    ) -> tuple[float, float]:
        """The (pan, tilt) that brings a subject seen at normalised offset
        (dx, dy) (docs/conventions.md, Offsets) to the image centre."""
        x_px, y_px = dx * width / 2.0, dy * height / 2.0
        K = self.camera_matrix(width, height, zoom_level)
        if method == "ray":
            return _ray_target(K, self.dist, width, height, x_px, y_px, pan, tilt)
        if method == "atan":
            return (pan + math.degrees(math.atan(x_px / K[0, 0])), tilt + math.degrees(math.atan(y_px / K[1, 1])))
        if method == "thesis":
            if self.degrees_per_pixel is None:
                raise CalibrationMismatch(
                    [
                        Problem(
                            self.source or f"calibration {self.id}",
                            "has no thesis degrees-per-pixel (the board never moved far enough across its views): "
                            'use conversion = "ray" or recalibrate on the rig with `selfcam calibrate --site`',
                            key="degrees_per_pixel",
                        )
                    ]
                )
            sx = self.image_size[0] / width / zoom.focal_scale(zoom_level)
            sy = self.image_size[1] / height / zoom.focal_scale(zoom_level)
            return (pan + x_px * sx * self.degrees_per_pixel[0], tilt + y_px * sy * self.degrees_per_pixel[1])
        raise ValueError(f"unknown conversion method {method!r}; allowed: {', '.join(METHODS)}")

    def to_json(self) -> dict:
        return {
            "rig_id": self.rig_id,
            "date": self.date,
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": np.asarray(self.dist).ravel().tolist(),
            "rms": self.rms,
            "degrees_per_pixel": list(self.degrees_per_pixel) if self.degrees_per_pixel else None,
            **self.extra,
        }

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_json(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise bad_input(path, "calibration file not found; make one with `selfcam calibrate`") from None
        except json.JSONDecodeError as error:
            raise bad_input(path, f"not valid JSON: {error.msg}", line=error.lineno) from None
        if not isinstance(data, dict):
            raise bad_input(path, "must be a JSON object as written by `selfcam calibrate`")
        return cls.from_json(data, source=str(path))

    @classmethod
    def from_json(cls, data: dict, source: str = "calibration") -> Calibration:
        problems = ProblemList(source)
        K = _numbers(data.get("K", []))
        if K is None or K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
            problems.add("must be a 3×3 camera matrix with positive fx, fy", key="K", value=data.get("K"))
        size = data.get("image_size")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            problems.add("must be [width, height] in pixels", key="image_size", value=size)
        dist = _numbers(data.get("dist") or [0.0] * 5)
        if dist is None or dist.ndim != 1 or dist.size not in (4, 5, 8, 12, 14):
            problems.add(
                "must be a list of 4, 5, 8, 12 or 14 OpenCV distortion coefficients", key="dist", value=data.get("dist")
            )
        dpp = data.get("degrees_per_pixel")
        dpp_array = _numbers(dpp) if dpp is not None else np.ones(2)
        if dpp_array is None or dpp_array.shape != (2,) or not np.all(dpp_array > 0):
            problems.add("must be [x, y] positive degrees per pixel, or null", key="degrees_per_pixel", value=dpp)
        problems.raise_if_any()
        known = {"rig_id", "date", "image_size", "K", "dist", "rms", "degrees_per_pixel"}
        return cls(
            K=K,
            image_size=(size[0], size[1]),
            dist=dist,
            degrees_per_pixel=(float(dpp[0]), float(dpp[1])) if dpp else None,
            rms=data.get("rms"),
            rig_id=str(data.get("rig_id", "unknown")),
            date=str(data.get("date", "")),
            extra={k: v for k, v in data.items() if k not in known},
            source=source,
        )


def _numbers(value: object) -> np.ndarray | None:
    """``value`` as a float array, or None when it is not made of numbers."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    return array if np.all(np.isfinite(array)) else None


def undistorted_ray(K: np.ndarray, dist: np.ndarray, u: float, v: float) -> np.ndarray:
    """The camera-frame direction of the scene point imaged at pixel (u, v) of a
    raw (distorted) frame."""
    if not np.any(dist):
        return geometry.pixel_ray(K, u, v)
    normalised = cv2.undistortPoints(np.array([[[u, v]]], dtype=np.float64), K, dist)
    x, y = normalised.ravel()
    return np.array([x, y, 1.0])


def _ray_target(
    K: np.ndarray, dist: np.ndarray, width: int, height: int, x_px: float, y_px: float, pan: float, tilt: float
) -> tuple[float, float]:
    """Point the head so that the image centre's ray lands on the subject's ray."""
    centre_u, centre_v = width / 2.0, height / 2.0
    subject_cam = undistorted_ray(K, dist, centre_u + x_px, centre_v - y_px)
    subject_world = geometry.camera_to_world(pan, tilt) @ subject_cam
    target_pan, target_tilt = geometry.pan_tilt_of_direction(subject_world)
    centre_cam = undistorted_ray(K, dist, centre_u, centre_v)
    # The image centre need not be the optical axis (cx, cy ≠ W/2, H/2): correct
    # by the angle between them, iterated to a fixed point (two rounds suffice).
    goal_pan, goal_tilt = target_pan, target_tilt
    for _ in range(3):
        seen = geometry.pan_tilt_of_direction(geometry.camera_to_world(goal_pan, goal_tilt) @ centre_cam)
        goal_pan += target_pan - seen[0]
        goal_tilt += target_tilt - seen[1]
    return goal_pan, goal_tilt
