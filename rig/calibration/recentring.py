"""How far each conversion's gimbal target misses the pose that truly centres
a subject, across the field of view, in motor steps: against the simulator's
exact camera matrix, or measured on the rig with the board of a sweep."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rig.calibration import geometry
from rig.calibration.fit import Pattern, Progress, View, no_progress
from rig.calibration.model import METHODS, Calibration
from rig.calibration.sweep import capture_view
from rig.gimbals.base import StepSize
from rig.rig import Rig

# Where in the frame conversions are judged, as normalised offsets (docs/conventions.md, Offsets).
FIELD_POINTS: tuple[tuple[str, float, float], ...] = (
    ("centre", 0.0, 0.0),
    ("half right", 0.5, 0.0),
    ("half up", 0.0, 0.5),
    ("left edge", -1.0, 0.0),
    ("right edge", 1.0, 0.0),
    ("top edge", 0.0, 1.0),
    ("bottom edge", 0.0, -1.0),
    ("top-left corner", -1.0, 1.0),
    ("top-right corner", 1.0, 1.0),
    ("bottom-left corner", -1.0, -1.0),
    ("bottom-right corner", 1.0, -1.0),
)


@dataclass(frozen=True)
class RecentringError:
    """How far (in motor steps) a conversion's target misses the pose that
    truly centres the subject; None where it could not be measured."""

    point: str
    method: str
    dx: float
    dy: float
    pan_steps: float | None
    tilt_steps: float | None

    @property
    def worst_steps(self) -> float | None:
        if self.pan_steps is None or self.tilt_steps is None:
            return None
        return max(abs(self.pan_steps), abs(self.tilt_steps))


def exact_centring_pose(
    K: np.ndarray, width: int, height: int, pan: float, tilt: float, dx: float, dy: float
) -> tuple[float, float]:
    """Ground truth for a distortion-free camera with matrix K turning about its
    centre: the pose that puts the scene point seen at (dx, dy) from (pan,
    tilt) on the image centre, solved by Newton's method on the projection."""
    u, v = width / 2 * (1 + dx), height / 2 * (1 - dy)
    point = geometry.camera_to_world(pan, tilt) @ np.linalg.solve(K, [u, v, 1.0])
    goal = np.array([width / 2, height / 2])
    pose = np.array(geometry.pan_tilt_of_direction(point))
    for _ in range(8):
        seen = geometry.project(K, *pose, np.zeros(3), point[None])[0]
        if np.abs(seen - goal).max() < 1e-9:
            break
        jacobian = np.stack(
            [(geometry.project(K, *(pose + h), np.zeros(3), point[None])[0] - seen) / 1e-6 for h in np.eye(2) * 1e-6],
            axis=1,
        )
        pose -= np.linalg.solve(jacobian, seen - goal)
    return float(pose[0]), float(pose[1])


def recentring_errors(
    calibration: Calibration,
    true_K: np.ndarray,
    width: int,
    height: int,
    pan: float,
    tilt: float,
    steps: StepSize,
    methods: Sequence[str] = METHODS,
    points: Sequence[tuple[str, float, float]] = FIELD_POINTS,
) -> list[RecentringError]:
    """Each method's target against the exact centring pose of a camera with
    matrix ``true_K`` (the simulator's truth), at each field point."""
    errors = []
    for name, dx, dy in points:
        exact = exact_centring_pose(true_K, width, height, pan, tilt, dx, dy)
        for method in methods:
            target = calibration.offset_to_target(
                dx, dy, width=width, height=height, zoom_level=0, pan=pan, tilt=tilt, method=method
            )
            errors.append(
                RecentringError(
                    name, method, dx, dy, (target[0] - exact[0]) / steps.pan, (target[1] - exact[1]) / steps.tilt
                )
            )
    return errors


def measure_recentring(
    rig: Rig,
    calibration: Calibration,
    pattern: Pattern,
    views: Sequence[View],
    methods: Sequence[str] = METHODS,
    points: Sequence[tuple[str, float, float]] = FIELD_POINTS,
    progress: Progress = no_progress,
) -> list[RecentringError]:
    """Recentring measured on the rig, needing no ground truth: for each field
    point take the sweep view whose board corner lies nearest it, convert that
    corner's offset by each method, move there, find the board again and see
    how far from the centre the corner landed, in motor steps."""
    width, height = rig.camera.resolution
    errors = []
    for (name, _, _), (view, corner) in progress(list(zip(points, _nearest_corners(views, points, width, height)))):
        dx, dy = _offset_of(view.corners[corner, 0], width, height)
        for method in methods:
            errors.append(_recentre_once(rig, calibration, pattern, view, corner, method, name, dx, dy))
    return errors


def _nearest_corners(
    views: Sequence[View], points: Sequence[tuple[str, float, float]], width: int, height: int
) -> list[tuple[View, int]]:
    """For each field point, the (view, corner index) whose offset is nearest."""
    candidates = [
        (view, index, _offset_of(uv, width, height)) for view in views for index, uv in enumerate(view.corners[:, 0])
    ]
    return [min(candidates, key=lambda c: math.dist(c[2], (dx, dy)))[:2] for _, dx, dy in points]


def _offset_of(uv: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """A pixel position as a normalised offset from the image centre (docs/conventions.md, Offsets)."""
    return float((uv[0] - width / 2) / (width / 2)), float(-(uv[1] - height / 2) / (height / 2))


def _recentre_once(
    rig: Rig,
    calibration: Calibration,
    pattern: Pattern,
    view: View,
    corner: int,
    method: str,
    name: str,
    dx: float,
    dy: float,
) -> RecentringError:
    width, height = rig.camera.resolution
    target = calibration.offset_to_target(
        dx, dy, width=width, height=height, zoom_level=0, pan=view.pose[0], tilt=view.pose[1], method=method
    )
    if not rig.gimbal.limits.contains(*target):
        return RecentringError(name, method, dx, dy, None, None)
    landed, _ = capture_view(rig, pattern, *target, f"recentre-{name}-{method}")
    if landed is None:
        return RecentringError(name, method, dx, dy, None, None)
    left_dx, left_dy = _offset_of(landed.corners[corner, 0], width, height)
    # What is left is small, so the exact conversion measures it in degrees.
    fix = calibration.offset_to_target(
        left_dx,
        left_dy,
        width=width,
        height=height,
        zoom_level=0,
        pan=landed.pose[0],
        tilt=landed.pose[1],
        method="ray",
    )
    steps = rig.gimbal.steps
    return RecentringError(
        name, method, dx, dy, (landed.pose[0] - fix[0]) / steps.pan, (landed.pose[1] - fix[1]) / steps.tilt
    )


def recentring_table(errors: Sequence[RecentringError]) -> str:
    """Errors as a text table: one row per field point, pan and tilt steps per method."""
    methods = list(dict.fromkeys(e.method for e in errors))
    rows = list(dict.fromkeys((e.point, e.dx, e.dy) for e in errors))
    by_key = {(e.point, e.method): e for e in errors}
    header = f"{'where':20s} {'dx':>6s} {'dy':>6s}" + "".join(f" | {m + ' pan':>11s} {'tilt':>6s}" for m in methods)
    lines = [header, "-" * len(header)]
    for point, dx, dy in rows:
        cells = []
        for method in methods:
            error = by_key[(point, method)]
            cells.append(
                " | "
                + (
                    "   not measured   "
                    if error.pan_steps is None
                    else f"{error.pan_steps:+11.2f} {error.tilt_steps:+6.2f}"
                )
            )
        lines.append(f"{point:20s} {dx:+6.2f} {dy:+6.2f}" + "".join(cells))
    return "\n".join(lines)


def recentring_json(errors: Sequence[RecentringError]) -> list[dict]:
    return [
        {
            "where": e.point,
            "method": e.method,
            "dx": round(e.dx, 4),
            "dy": round(e.dy, 4),
            "pan_steps": None if e.pan_steps is None else round(e.pan_steps, 3),
            "tilt_steps": None if e.tilt_steps is None else round(e.tilt_steps, 3),
        }
        for e in errors
    ]
