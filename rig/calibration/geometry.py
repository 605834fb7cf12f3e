"""Pan-tilt geometry shared by the simulated world and the calibration.

World axes: x to the right along the bench, y forward (away from the rig), z up.
Camera axes (OpenCV): x right, y down, z along the optical axis. At pan = tilt =
0 the camera looks along +y, level. Pan turns about the world's vertical axis
(positive = right), tilt about the camera's horizontal axis (positive = up).
"""

from __future__ import annotations

import math

import numpy as np


def camera_to_world(pan_deg: float, tilt_deg: float) -> np.ndarray:
    """Rotation whose columns are the camera's x, y, z axes in world coordinates."""
    p, t = math.radians(pan_deg), math.radians(tilt_deg)
    forward = np.array([math.sin(p) * math.cos(t), math.cos(p) * math.cos(t), math.sin(t)])
    right = np.array([math.cos(p), -math.sin(p), 0.0])
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def pan_tilt_of_direction(direction: np.ndarray) -> tuple[float, float]:
    """The (pan, tilt) in degrees that points the optical axis along ``direction``."""
    x, y, z = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    return math.degrees(math.atan2(x, y)), math.degrees(math.asin(max(-1.0, min(1.0, z))))


def pixel_ray(K: np.ndarray, u: float, v: float) -> np.ndarray:
    """The camera-frame direction through pixel (u, v) of an undistorted image."""
    return np.linalg.solve(K, np.array([u, v, 1.0]))


def project(K: np.ndarray, pan_deg: float, tilt_deg: float, centre: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N×2) of world points (N×3); NaN for points behind the camera."""
    rotation = camera_to_world(pan_deg, tilt_deg).T
    cam = (np.asarray(points_world, dtype=float) - centre) @ rotation.T
    pix = cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pix[:, :2] / pix[:, 2:3]
    uv[cam[:, 2] <= 0] = np.nan
    return uv


def plane_homography(
    K: np.ndarray,
    pan_deg: float,
    tilt_deg: float,
    centre: np.ndarray,
    origin: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
) -> np.ndarray:
    """The 3×3 homography from plane coordinates (a, b) — the world point
    origin + a·axis_u + b·axis_v — to image pixels: H = K·Rᵀ·[u v (o − C)]."""
    rotation = camera_to_world(pan_deg, tilt_deg).T
    basis = np.stack([axis_u, axis_v, np.asarray(origin, dtype=float) - centre], axis=1)
    return K @ rotation @ basis
