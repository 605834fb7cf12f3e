"""Calibrating on the rig: the gimbal visits a grid of poses around a
chessboard it was pointed at, each pose's frame is searched for the board, and
the views are fitted as photos are (``rig.calibration.fit``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rig.calibration.fit import Pattern, Progress, View, build_calibration, find_corners, no_progress, views_needed
from rig.calibration.model import Calibration
from rig.files import atomic_write_image
from rig.rig import Rig
from validation.problems import bad_input

DEFAULT_POSES = 54  # the thesis used more than 50 views
PROBE_DEG = 1.0  # a first small move on each axis tells how far the board moves per degree
MARGIN_FRACTION = 0.04  # the board keeps this share of the frame clear of the edges


def capture_view(rig: Rig, pattern: Pattern, pan: float, tilt: float, name: str) -> tuple[View | None, np.ndarray]:
    """Move, grab a frame exposed after the move, and look for the board."""
    pose = rig.move_to(pan, tilt, 0)
    frame = rig.frame()
    corners = find_corners(frame, pattern)
    view = None if corners is None else View(name, corners, (pose.pan, pose.tilt))
    return view, frame


def sweep_range(rig: Rig, pattern: Pattern, centre: View, image_size: tuple[int, int]) -> tuple[float, float]:
    """How far (degrees) the head can pan and tilt either way from ``centre``
    with the whole board staying in view: a probe move on each axis measures
    the board's pixels per degree, and the free room around it in the centred
    view divides by that."""
    corners = centre.corners.reshape(-1, 2)
    span = corners.max(axis=0) - corners.min(axis=0)
    square = span / (np.array(pattern.size) - 1)  # the outer squares reach one more square out
    board_half = span / 2 + square
    room = np.array(image_size) / 2 - np.abs(centre.centroid - np.array(image_size) / 2)
    free = room - board_half - MARGIN_FRACTION * np.array(image_size)
    if np.any(free < 0.1 * np.array(image_size)):
        raise bad_input(
            "calibration target",
            "the chessboard fills too much of the frame for the head to move "
            "it around: put it further from the camera or use a smaller board",
        )
    pixels_per_degree = [_probe(rig, pattern, centre, axis) for axis in (0, 1)]
    return free[0] / pixels_per_degree[0], free[1] / pixels_per_degree[1]


def _probe(rig: Rig, pattern: Pattern, centre: View, axis: int) -> float:
    """Pixels the board moves per degree along one axis (0 pan, 1 tilt)."""
    step = PROBE_DEG
    while step >= PROBE_DEG / 8:
        pan, tilt = centre.pose[0] + step * (axis == 0), centre.pose[1] + step * (axis == 1)
        view, _ = capture_view(rig, pattern, pan, tilt, "probe")
        if view is not None:
            moved = abs(view.centroid[axis] - centre.centroid[axis])
            return moved / abs(view.pose[axis] - centre.pose[axis])
        step /= 2
    raise bad_input(
        "calibration target",
        f"the chessboard is lost when the head moves {PROBE_DEG / 8:.3f}° "
        "from where it was found: check the gimbal moves the camera",
    )


def grid_poses(
    centre: tuple[float, float], pan_half: float, tilt_half: float, count: int = DEFAULT_POSES
) -> list[tuple[float, float]]:
    """``centre`` first (the thesis's reference view), then at least ``count``
    poses on a grid over ±pan_half × ±tilt_half, row by row, alternating
    direction so the head never swings back across the whole range."""
    columns = max(2, round(math.sqrt(count * pan_half / tilt_half)))
    rows = max(2, math.ceil(count / columns))
    pans = np.linspace(centre[0] - pan_half, centre[0] + pan_half, columns)
    tilts = np.linspace(centre[1] + tilt_half, centre[1] - tilt_half, rows)
    poses = [centre]
    for row, tilt in enumerate(tilts):
        for pan in pans if row % 2 == 0 else pans[::-1]:
            poses.append((float(pan), float(tilt)))
    return poses


def calibrate_on_rig(
    rig: Rig,
    pattern: Pattern,
    *,
    centre: tuple[float, float] | None = None,
    count: int = DEFAULT_POSES,
    rig_id: str = "unknown",
    source: str = "rig",
    frames_dir: str | Path | None = None,
    progress: Progress = no_progress,
) -> tuple[Calibration, list[View]]:
    """Sweep the head over poses around a chessboard it was pointed at (at
    ``centre``, else where it stands), find the board in each frame and
    calibrate. Returns the calibration and the views it was made from; the
    head is left back at the centre pose."""
    start = centre if centre is not None else rig.gimbal.position()
    image_size = rig.camera.resolution
    first, frame = capture_view(rig, pattern, *start, "pose00")
    if first is None:
        raise bad_input(
            source,
            f"no {pattern} chessboard is in view at pan {start[0]:.2f}°, tilt {start[1]:.2f}°: "
            "point the camera at the board (or give --centre PAN,TILT) and run again",
        )
    _save_frame(frames_dir, first.name, frame)
    pan_half, tilt_half = sweep_range(rig, pattern, first, image_size)
    poses = [
        pose for pose in grid_poses(first.pose, pan_half, tilt_half, count)[1:] if rig.gimbal.limits.contains(*pose)
    ]
    views, missing = [first], []
    for index, (pan, tilt) in enumerate(progress(poses), start=1):
        view, frame = capture_view(rig, pattern, pan, tilt, f"pose{index:02d}")
        _save_frame(frames_dir, f"pose{index:02d}", frame)
        if view is None:
            missing.append(f"pose{index:02d}")
        else:
            views.append(view)
    rig.move_to(*first.pose, 0)
    if len(views) < views_needed(len(poses) + 1):
        raise bad_input(
            source,
            f"the chessboard was found at only {len(views)} of {len(poses) + 1} poses: "
            "check the board lies flat, evenly lit, and is not covered",
        )
    calibration = build_calibration(views, pattern, image_size, rig_id=rig_id, source=source, skipped=missing)
    return calibration, views


def _save_frame(frames_dir: str | Path | None, name: str, frame: np.ndarray) -> None:
    if frames_dir is not None:
        atomic_write_image(Path(frames_dir) / f"{name}.png", frame)
