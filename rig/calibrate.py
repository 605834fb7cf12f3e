"""Making a calibration (thesis 5.1, SPEC §8): find a chessboard in views,
fit K and distortion with OpenCV, measure each view's residual, and derive the
thesis's degrees-per-pixel from the views' rotations.

Views come either from photos in a folder or from an on-rig sweep: the gimbal
visits a grid of poses around a board it was pointed at, and each pose's frame
is searched for the board. The result is a ``rig.calibration.Calibration``.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np

from rig import geometry
from rig.calibration import METHODS, Calibration
from rig.files import atomic_write_image
from rig.gimbals.base import StepSize
from rig.problems import ProblemList, bad_input
from rig.rig import Rig

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
# The corner refinement window and stop rule of OpenCV's own calibration sample.
SUBPIX_WINDOW = (11, 11)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
MIN_VIEWS = 4  # fewer leaves K and 5 distortion terms poorly constrained
# A view takes part in an axis's degrees-per-pixel only when the board moved at
# least this share of the image along that axis: dividing by a shift of a few
# pixels would turn detection noise into wild ratios.
MIN_SHIFT_FRACTION = 0.05

T = TypeVar("T")
Progress = Callable[[Iterable[T]], Iterable[T]]


def _no_progress(items: Iterable[T]) -> Iterable[T]:
    return items


@dataclass(frozen=True)
class Pattern:
    """A chessboard: inner corners per row (columns) and per column (rows), and
    the side of one square in the user's unit (mm for the thesis board)."""

    columns: int
    rows: int
    square: float = 1.0

    @classmethod
    def parse(cls, text: str, square: float, source: str = "command line") -> "Pattern":
        problems = ProblemList(source)
        parts = text.lower().replace("×", "x").split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            problems.add("must be COLUMNSxROWS inner corners, e.g. 9x6", key="--pattern", value=text)
        elif min(int(p) for p in parts) < 2:
            problems.add("needs at least 2 inner corners each way", key="--pattern", value=text)
        if not (isinstance(square, (int, float)) and math.isfinite(square) and square > 0):
            problems.add("must be the positive side of one square (e.g. 24.5 for mm)",
                         key="--square", value=square)
        problems.raise_if_any()
        return cls(int(parts[0]), int(parts[1]), float(square))

    @property
    def size(self) -> tuple[int, int]:
        return self.columns, self.rows

    def object_points(self) -> np.ndarray:
        """The inner corners on the board plane (z = 0), row by row, N×3 float32."""
        grid = np.mgrid[0:self.columns, 0:self.rows].T.reshape(-1, 2)
        points = np.zeros((self.columns * self.rows, 3), np.float32)
        points[:, :2] = grid * self.square
        return points

    def __str__(self) -> str:
        return f"{self.columns}x{self.rows}"


@dataclass(frozen=True)
class View:
    """One image in which the board was found."""

    name: str
    corners: np.ndarray  # N×1×2 float32, OpenCV's order
    pose: tuple[float, float] | None = None  # gimbal (pan, tilt) when taken on the rig

    @property
    def centroid(self) -> np.ndarray:
        return self.corners.reshape(-1, 2).mean(axis=0)


def oriented(corners: np.ndarray, pattern: Pattern) -> np.ndarray:
    """OpenCV may list a board's corners from any end; list them row by row
    from the top-left corner as seen in the image, so that a corner keeps its
    index from view to view while the board stays roughly upright in view."""
    grid = corners.reshape(pattern.rows, pattern.columns, 2)
    if grid[0, -1, 0] < grid[0, 0, 0]:  # rows run right to left
        grid = grid[:, ::-1]
    if grid[-1, 0, 1] < grid[0, 0, 1]:  # columns run bottom to top
        grid = grid[::-1]
    return np.ascontiguousarray(grid).reshape(-1, 1, 2)


def find_corners(frame_bgr: np.ndarray, pattern: Pattern) -> np.ndarray | None:
    """The board's inner corners refined to sub-pixel accuracy, in ``oriented``
    order, or None."""
    gray = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY) if frame_bgr.ndim == 3 else frame_bgr
    found, corners = cv2.findChessboardCorners(gray, pattern.size)
    if not found:
        return None
    return oriented(cv2.cornerSubPix(gray, corners, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA), pattern)


# ----------------------------------------------------------------- photos


def image_files(folder: str | Path) -> list[Path]:
    """The image files directly inside ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise bad_input(folder, "is not a folder; give --images the folder that holds the chessboard photos")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise bad_input(folder, f"holds no images ({', '.join(IMAGE_SUFFIXES)}); "
                                "put the chessboard photos there or point --images elsewhere")
    return files


def read_images(files: Sequence[Path], progress: Progress = _no_progress) -> list[tuple[str, np.ndarray]]:
    """Every file decoded; all must decode and share one size."""
    problems = ProblemList(str(Path(files[0]).parent))
    frames = []
    for path in progress(files):
        frame = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if frame is None:
            problems.add("OpenCV cannot read this image; replace or remove it", item=path.name)
        else:
            frames.append((path.name, frame))
    problems.raise_if_any()
    _check_one_size(frames, problems)
    return frames


def _check_one_size(frames: Sequence[tuple[str, np.ndarray]], problems: ProblemList) -> None:
    sizes = [frame.shape[1::-1] for _, frame in frames]
    common = max(set(sizes), key=sizes.count)
    for (name, _), size in zip(frames, sizes):
        if size != common:
            problems.add(f"is {size[0]}×{size[1]} but most images are {common[0]}×{common[1]}; "
                         "a calibration holds for one resolution: calibrate each resolution "
                         "from its own folder", item=name)
    problems.raise_if_any()


def detect_views(frames: Sequence[tuple[str, np.ndarray]], pattern: Pattern, source: str,
                 progress: Progress = _no_progress) -> tuple[list[View], list[str]]:
    """The views in which the board is found, and the names where it is not.
    Raises BadInput when it is missing from most of them."""
    views, missing = [], []
    for name, frame in progress(frames):
        corners = find_corners(frame, pattern)
        if corners is None:
            missing.append(name)
        else:
            views.append(View(name, corners))
    if len(views) < views_needed(len(frames)):
        raise bad_input(source, _missing_board_message(frames, pattern, len(views), missing),
                        key="--pattern", value=str(pattern))
    return views, missing


def views_needed(images: int) -> int:
    """The board must be found in most images, and in enough of them."""
    return max(MIN_VIEWS, math.ceil(images / 2))


def _missing_board_message(frames: Sequence[tuple[str, np.ndarray]], pattern: Pattern,
                           found: int, missing: list[str]) -> str:
    shown = ", ".join(missing[:8]) + (f" and {len(missing) - 8} more" if len(missing) > 8 else "")
    message = (f"a {pattern} chessboard was found in only {found} of {len(frames)} images "
               f"(need at least {views_needed(len(frames))}); not found in {shown}. ")
    hint = _pattern_hint(frames, pattern, missing)
    return message + (hint or "Check that --pattern counts INNER corners (a board of 10×7 squares "
                               "is 9x6), and that the whole board is in view, sharp and evenly lit.")


def _pattern_hint(frames: Sequence[tuple[str, np.ndarray]], pattern: Pattern,
                  missing: list[str]) -> str | None:
    """When the squares were counted instead of the inner corners, say so."""
    inner = Pattern(pattern.columns - 1, pattern.rows - 1, pattern.square)
    if min(inner.size) < 2:
        return None
    first_missing = next(frame for name, frame in frames if name == missing[0])
    if find_corners(first_missing, inner) is not None:
        return (f"A {inner} board is found there: --pattern counts inner corners, "
                f"so try --pattern {inner}.")
    return None


# ----------------------------------------------------------------- fitting


@dataclass(frozen=True)
class Fit:
    """What calibrateCamera found."""

    K: np.ndarray
    dist: np.ndarray
    rms: float
    K_std: np.ndarray  # standard deviations of fx, fy, cx, cy
    rotations: list[np.ndarray]  # per view: board → camera, 3×3
    view_rms: np.ndarray  # per view: RMS reprojection error in pixels
    view_max: np.ndarray  # per view: largest corner error in pixels


def fit_intrinsics(views: Sequence[View], pattern: Pattern, image_size: tuple[int, int],
                   flags: int = 0) -> Fit:
    """K, distortion and per-view poses by OpenCV's calibrateCamera (Zhang's
    closed form, then Levenberg-Marquardt on the reprojection error, eq. 5.10)."""
    objects = [pattern.object_points()] * len(views)
    images = [view.corners for view in views]
    rms, K, dist, rvecs, tvecs, std_intrinsics, _, per_view = cv2.calibrateCameraExtended(
        objects, images, image_size, None, None, flags=flags)
    errors = [_corner_errors(pattern, view, K, dist, rvec, tvec)
              for view, rvec, tvec in zip(views, rvecs, tvecs)]
    return Fit(K=K, dist=dist.ravel(), rms=float(rms), K_std=std_intrinsics.ravel()[:4],
               rotations=[cv2.Rodrigues(rvec)[0] for rvec in rvecs],
               view_rms=np.asarray(per_view).ravel(),
               view_max=np.array([e.max() for e in errors]))


def _corner_errors(pattern: Pattern, view: View, K: np.ndarray, dist: np.ndarray,
                   rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    projected, _ = cv2.projectPoints(pattern.object_points(), rvec, tvec, K, dist)
    return np.linalg.norm(projected.reshape(-1, 2) - view.corners.reshape(-1, 2), axis=1)


# ----------------------------------------------------------------- degrees per pixel


def euler_zyx(rotation: np.ndarray) -> tuple[float, float, float]:
    """ZYX Tait-Bryan angles (degrees) of R = Rz(roll)·Ry(yaw)·Rx(pitch) in the
    camera frame (z optical axis, y down, x right): yaw turns the view sideways
    like a pan, pitch up and down like a tilt."""
    yaw = math.asin(max(-1.0, min(1.0, -rotation[2, 0])))
    roll = math.atan2(rotation[1, 0], rotation[0, 0])
    pitch = math.atan2(rotation[2, 1], rotation[2, 2])
    return math.degrees(roll), math.degrees(yaw), math.degrees(pitch)


def reference_view(views: Sequence[View], image_size: tuple[int, int]) -> int:
    """The thesis starts from the view with the board centred: on the rig that
    is the first pose; among photos, the one whose board is nearest the centre."""
    if views[0].pose is not None:
        return 0
    centre = np.array(image_size, dtype=float) / 2
    return int(np.argmin([np.linalg.norm(view.centroid - centre) for view in views]))


@dataclass(frozen=True)
class DegreesPerPixel:
    """Per-axis degrees per pixel and how many views each was averaged over."""

    x: float | None
    y: float | None
    samples: tuple[int, int]


def average_degrees_per_pixel(angles: np.ndarray, shifts: np.ndarray,
                              image_size: tuple[int, int]) -> DegreesPerPixel:
    """Thesis 5.1: each view's rotation from the reference view divided by the
    board's pixel displacement, per axis, averaged over the views. ``angles``
    and ``shifts`` are M×2 (x then y); views that hardly moved along an axis
    are left out of that axis."""
    values, counts = [], []
    for axis in (0, 1):
        moved = np.abs(shifts[:, axis]) >= MIN_SHIFT_FRACTION * image_size[axis]
        ratios = np.abs(angles[moved, axis]) / np.abs(shifts[moved, axis])
        values.append(float(ratios.mean()) if ratios.size else None)
        counts.append(int(ratios.size))
    return DegreesPerPixel(values[0], values[1], (counts[0], counts[1]))


def board_rotations(fit: Fit, reference: int) -> np.ndarray:
    """Per view (yaw, pitch) in degrees of the camera's rotation from the
    reference view, from the board's poses: ΔR = R_view · R_refᵀ."""
    base = fit.rotations[reference]
    return np.array([euler_zyx(rotation @ base.T)[1:] for rotation in fit.rotations])


def board_shifts(views: Sequence[View], reference: int) -> np.ndarray:
    """Per view, the board's pixel displacement (u, v) from the reference view."""
    base = views[reference].centroid
    return np.array([view.centroid - base for view in views])


def gimbal_rotations(views: Sequence[View], reference: int) -> np.ndarray:
    """Per view, the gimbal's (pan, tilt) change from the reference pose."""
    base = np.array(views[reference].pose)
    return np.array([np.array(view.pose) - base for view in views])


# ----------------------------------------------------------------- the calibration


def build_calibration(views: Sequence[View], pattern: Pattern, image_size: tuple[int, int], *,
                      rig_id: str, source: str, skipped: Sequence[str] = ()) -> Calibration:
    """Fit K and distortion and derive the thesis's degrees per pixel."""
    fit = fit_intrinsics(views, pattern, image_size)
    reference = reference_view(views, image_size)
    rotations, shifts = board_rotations(fit, reference), board_shifts(views, reference)
    thesis = average_degrees_per_pixel(rotations, shifts, image_size)
    measured = thesis.x is not None and thesis.y is not None
    extra = {
        "created": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "source": source,
        "pattern": {"columns": pattern.columns, "rows": pattern.rows, "square": pattern.square},
        "K_std": fit.K_std.tolist(),
        "degrees_per_pixel_samples": list(thesis.samples),
        "degrees_per_pixel_from_K": [math.degrees(math.atan(1.0 / fit.K[0, 0])),
                                     math.degrees(math.atan(1.0 / fit.K[1, 1]))],
        "reference_view": views[reference].name,
        "per_view": _per_view_table(views, fit, rotations, shifts),
        "skipped": list(skipped),
    }
    if all(view.pose is not None for view in views):
        gimbal = average_degrees_per_pixel(gimbal_rotations(views, reference), shifts, image_size)
        if gimbal.x is not None and gimbal.y is not None:
            extra["degrees_per_pixel_gimbal"] = [gimbal.x, gimbal.y]
    now = dt.date.today().isoformat()
    # K stands without the thesis figure; where the board never moved far
    # enough along an axis it is left out (null) rather than guessed.
    return Calibration(K=fit.K, image_size=image_size, dist=fit.dist,
                       degrees_per_pixel=(thesis.x, thesis.y) if measured else None, rms=fit.rms,
                       rig_id=rig_id, date=now, extra=extra)


def _per_view_table(views: Sequence[View], fit: Fit, rotations: np.ndarray,
                    shifts: np.ndarray) -> list[dict]:
    rows = []
    for i, view in enumerate(views):
        row = {"name": view.name, "rms_px": round(float(fit.view_rms[i]), 4),
               "max_px": round(float(fit.view_max[i]), 4),
               "shift_px": [round(float(s), 2) for s in shifts[i]],
               "rotation_deg": [round(float(a), 4) for a in rotations[i]]}
        if view.pose is not None:
            row["pan"], row["tilt"] = view.pose
        rows.append(row)
    return rows


def calibrate_images(folder: str | Path, pattern: Pattern, *, rig_id: str = "unknown",
                     progress: Progress = _no_progress) -> Calibration:
    """The calibration from a folder of chessboard photos."""
    frames = read_images(image_files(folder), progress)
    views, missing = detect_views(frames, pattern, str(folder), progress)
    height, width = frames[0][1].shape[:2]
    return build_calibration(views, pattern, (width, height), rig_id=rig_id,
                             source=f"images:{Path(folder).resolve()}", skipped=missing)


# ----------------------------------------------------------------- on the rig

DEFAULT_POSES = 54  # the thesis used more than 50 views
PROBE_DEG = 1.0  # a first small move on each axis tells how far the board moves per degree
MARGIN_FRACTION = 0.04  # the board keeps this share of the frame clear of the edges


def capture_view(rig: Rig, pattern: Pattern, pan: float, tilt: float,
                 name: str) -> tuple[View | None, np.ndarray]:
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
        raise bad_input("calibration target", "the chessboard fills too much of the frame for the head to move "
                                              "it around: put it further from the camera or use a smaller board")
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
    raise bad_input("calibration target", f"the chessboard is lost when the head moves {PROBE_DEG / 8:.3f}° "
                                          "from where it was found: check the gimbal moves the camera")


def grid_poses(centre: tuple[float, float], pan_half: float, tilt_half: float,
               count: int = DEFAULT_POSES) -> list[tuple[float, float]]:
    """``centre`` first (the thesis's reference view), then at least ``count``
    poses on a grid over ±pan_half × ±tilt_half, row by row, alternating
    direction so the head never swings back across the whole range."""
    columns = max(2, round(math.sqrt(count * pan_half / tilt_half)))
    rows = max(2, math.ceil(count / columns))
    pans = np.linspace(centre[0] - pan_half, centre[0] + pan_half, columns)
    tilts = np.linspace(centre[1] + tilt_half, centre[1] - tilt_half, rows)
    poses = [centre]
    for row, tilt in enumerate(tilts):
        for pan in (pans if row % 2 == 0 else pans[::-1]):
            poses.append((float(pan), float(tilt)))
    return poses


def calibrate_on_rig(rig: Rig, pattern: Pattern, *, centre: tuple[float, float] | None = None,
                     count: int = DEFAULT_POSES, rig_id: str = "unknown", source: str = "rig",
                     frames_dir: str | Path | None = None,
                     progress: Progress = _no_progress) -> tuple[Calibration, list[View]]:
    """Sweep the head over poses around a chessboard it was pointed at (at
    ``centre``, else where it stands), find the board in each frame and
    calibrate. Returns the calibration and the views it was made from; the
    head is left back at the centre pose."""
    start = centre if centre is not None else rig.gimbal.position()
    image_size = rig.camera.resolution
    first, frame = capture_view(rig, pattern, *start, "pose00")
    if first is None:
        raise bad_input(source, f"no {pattern} chessboard is in view at pan {start[0]:.2f}°, tilt {start[1]:.2f}°: "
                                "point the camera at the board (or give --centre PAN,TILT) and run again")
    _save_frame(frames_dir, first.name, frame)
    pan_half, tilt_half = sweep_range(rig, pattern, first, image_size)
    poses = [pose for pose in grid_poses(first.pose, pan_half, tilt_half, count)[1:]
             if rig.gimbal.limits.contains(*pose)]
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
        raise bad_input(source, f"the chessboard was found at only {len(views)} of {len(poses) + 1} poses: "
                                "check the board lies flat, evenly lit, and is not covered")
    calibration = build_calibration(views, pattern, image_size, rig_id=rig_id, source=source, skipped=missing)
    return calibration, views


def _save_frame(frames_dir: str | Path | None, name: str, frame: np.ndarray) -> None:
    if frames_dir is not None:
        atomic_write_image(Path(frames_dir) / f"{name}.png", frame)


# ----------------------------------------------------------------- recentring errors

# Where in the frame conversions are judged, as normalised offsets (SPEC §2).
FIELD_POINTS: tuple[tuple[str, float, float], ...] = (
    ("centre", 0.0, 0.0), ("half right", 0.5, 0.0), ("half up", 0.0, 0.5),
    ("left edge", -1.0, 0.0), ("right edge", 1.0, 0.0), ("top edge", 0.0, 1.0), ("bottom edge", 0.0, -1.0),
    ("top-left corner", -1.0, 1.0), ("top-right corner", 1.0, 1.0),
    ("bottom-left corner", -1.0, -1.0), ("bottom-right corner", 1.0, -1.0),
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


def exact_centring_pose(K: np.ndarray, width: int, height: int, pan: float, tilt: float,
                        dx: float, dy: float) -> tuple[float, float]:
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
        jacobian = np.stack([(geometry.project(K, *(pose + h), np.zeros(3), point[None])[0] - seen) / 1e-6
                             for h in np.eye(2) * 1e-6], axis=1)
        pose -= np.linalg.solve(jacobian, seen - goal)
    return float(pose[0]), float(pose[1])


def recentring_errors(calibration: Calibration, true_K: np.ndarray, width: int, height: int,
                      pan: float, tilt: float, steps: StepSize, methods: Sequence[str] = METHODS,
                      points: Sequence[tuple[str, float, float]] = FIELD_POINTS) -> list[RecentringError]:
    """Each method's target against the exact centring pose of a camera with
    matrix ``true_K`` (the simulator's truth), at each field point."""
    errors = []
    for name, dx, dy in points:
        exact = exact_centring_pose(true_K, width, height, pan, tilt, dx, dy)
        for method in methods:
            target = calibration.offset_to_target(dx, dy, width=width, height=height, zoom_level=0,
                                                  pan=pan, tilt=tilt, method=method)
            errors.append(RecentringError(name, method, dx, dy, (target[0] - exact[0]) / steps.pan,
                                          (target[1] - exact[1]) / steps.tilt))
    return errors


def measure_recentring(rig: Rig, calibration: Calibration, pattern: Pattern, views: Sequence[View],
                       methods: Sequence[str] = METHODS,
                       points: Sequence[tuple[str, float, float]] = FIELD_POINTS,
                       progress: Progress = _no_progress) -> list[RecentringError]:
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


def _nearest_corners(views: Sequence[View], points: Sequence[tuple[str, float, float]],
                     width: int, height: int) -> list[tuple[View, int]]:
    """For each field point, the (view, corner index) whose offset is nearest."""
    candidates = [(view, index, _offset_of(uv, width, height))
                  for view in views for index, uv in enumerate(view.corners[:, 0])]
    return [min(candidates, key=lambda c: math.dist(c[2], (dx, dy)))[:2] for _, dx, dy in points]


def _offset_of(uv: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """A pixel position as a normalised offset from the image centre (SPEC §2)."""
    return float((uv[0] - width / 2) / (width / 2)), float(-(uv[1] - height / 2) / (height / 2))


def _recentre_once(rig: Rig, calibration: Calibration, pattern: Pattern, view: View, corner: int,
                   method: str, name: str, dx: float, dy: float) -> RecentringError:
    width, height = rig.camera.resolution
    target = calibration.offset_to_target(dx, dy, width=width, height=height, zoom_level=0,
                                          pan=view.pose[0], tilt=view.pose[1], method=method)
    if not rig.gimbal.limits.contains(*target):
        return RecentringError(name, method, dx, dy, None, None)
    landed, _ = capture_view(rig, pattern, *target, f"recentre-{name}-{method}")
    if landed is None:
        return RecentringError(name, method, dx, dy, None, None)
    left_dx, left_dy = _offset_of(landed.corners[corner, 0], width, height)
    # What is left is small, so the exact conversion measures it in degrees.
    fix = calibration.offset_to_target(left_dx, left_dy, width=width, height=height, zoom_level=0,
                                       pan=landed.pose[0], tilt=landed.pose[1], method="ray")
    steps = rig.gimbal.steps
    return RecentringError(name, method, dx, dy, (landed.pose[0] - fix[0]) / steps.pan,
                           (landed.pose[1] - fix[1]) / steps.tilt)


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
            cells.append(" | " + ("   not measured   " if error.pan_steps is None else
                                  f"{error.pan_steps:+11.2f} {error.tilt_steps:+6.2f}"))
        lines.append(f"{point:20s} {dx:+6.2f} {dy:+6.2f}" + "".join(cells))
    return "\n".join(lines)


def recentring_json(errors: Sequence[RecentringError]) -> list[dict]:
    return [{"where": e.point, "method": e.method, "dx": round(e.dx, 4), "dy": round(e.dy, 4),
             "pan_steps": None if e.pan_steps is None else round(e.pan_steps, 3),
             "tilt_steps": None if e.tilt_steps is None else round(e.tilt_steps, 3)} for e in errors]
