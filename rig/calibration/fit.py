"""Making a calibration (thesis 5.1): find a chessboard in views, fit K and
distortion with OpenCV, measure each view's residual, and derive the thesis's
degrees-per-pixel from the views' rotations.

Views come either from photos in a folder (here) or from an on-rig sweep
(``rig.calibration.sweep``: the gimbal visits a grid of poses around a board it
was pointed at). The result is a ``rig.calibration.model.Calibration``; how well
its conversions recentre is measured by ``rig.calibration.recentring``.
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

from rig.calibration.model import Calibration
from validation.problems import ProblemList, bad_input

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


def no_progress(items: Iterable[T]) -> Iterable[T]:
    return items


@dataclass(frozen=True)
class Pattern:
    """A chessboard: inner corners per row (columns) and per column (rows), and
    the side of one square in the user's unit (mm for the thesis board)."""

    columns: int
    rows: int
    square: float = 1.0

    @classmethod
    def parse(cls, text: str, square: float, source: str = "command line") -> Pattern:
        problems = ProblemList(source)
        parts = text.lower().replace("×", "x").split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            problems.add("must be COLUMNSxROWS inner corners, e.g. 9x6", key="--pattern", value=text)
        elif min(int(p) for p in parts) < 2:
            problems.add("needs at least 2 inner corners each way", key="--pattern", value=text)
        if not (isinstance(square, (int, float)) and math.isfinite(square) and square > 0):
            problems.add("must be the positive side of one square (e.g. 24.5 for mm)", key="--square", value=square)
        problems.raise_if_any()
        return cls(int(parts[0]), int(parts[1]), float(square))

    @property
    def size(self) -> tuple[int, int]:
        return self.columns, self.rows

    def object_points(self) -> np.ndarray:
        """The inner corners on the board plane (z = 0), row by row, N×3 float32."""
        grid = np.mgrid[0 : self.columns, 0 : self.rows].T.reshape(-1, 2)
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
        raise bad_input(
            folder,
            f"holds no images ({', '.join(IMAGE_SUFFIXES)}); "
            "put the chessboard photos there or point --images elsewhere",
        )
    return files


def read_images(files: Sequence[Path], progress: Progress = no_progress) -> list[tuple[str, np.ndarray]]:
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
            problems.add(
                f"is {size[0]}×{size[1]} but most images are {common[0]}×{common[1]}; "
                "a calibration holds for one resolution: calibrate each resolution "
                "from its own folder",
                item=name,
            )
    problems.raise_if_any()


def detect_views(
    frames: Sequence[tuple[str, np.ndarray]], pattern: Pattern, source: str, progress: Progress = no_progress
) -> tuple[list[View], list[str]]:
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
        raise bad_input(
            source, _missing_board_message(frames, pattern, len(views), missing), key="--pattern", value=str(pattern)
        )
    return views, missing


def views_needed(images: int) -> int:
    """The board must be found in most images, and in enough of them."""
    return max(MIN_VIEWS, math.ceil(images / 2))


def _missing_board_message(
    frames: Sequence[tuple[str, np.ndarray]], pattern: Pattern, found: int, missing: list[str]
) -> str:
    shown = ", ".join(missing[:8]) + (f" and {len(missing) - 8} more" if len(missing) > 8 else "")
    message = (
        f"a {pattern} chessboard was found in only {found} of {len(frames)} images "
        f"(need at least {views_needed(len(frames))}); not found in {shown}. "
    )
    hint = _pattern_hint(frames, pattern, missing)
    return message + (
        hint
        or "Check that --pattern counts INNER corners (a board of 10×7 squares "
        "is 9x6), and that the whole board is in view, sharp and evenly lit."
    )


def _pattern_hint(frames: Sequence[tuple[str, np.ndarray]], pattern: Pattern, missing: list[str]) -> str | None:
    """When the squares were counted instead of the inner corners, say so."""
    inner = Pattern(pattern.columns - 1, pattern.rows - 1, pattern.square)
    if min(inner.size) < 2:
        return None
    first_missing = next(frame for name, frame in frames if name == missing[0])
    if find_corners(first_missing, inner) is not None:
        return f"A {inner} board is found there: --pattern counts inner corners, so try --pattern {inner}."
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


def fit_intrinsics(views: Sequence[View], pattern: Pattern, image_size: tuple[int, int], flags: int = 0) -> Fit:
    """K, distortion and per-view poses by OpenCV's calibrateCamera (Zhang's
    closed form, then Levenberg-Marquardt on the reprojection error, eq. 5.10)."""
    objects = [pattern.object_points()] * len(views)
    images = [view.corners for view in views]
    rms, K, dist, rvecs, tvecs, std_intrinsics, _, per_view = cv2.calibrateCameraExtended(
        objects, images, image_size, None, None, flags=flags
    )
    errors = [_corner_errors(pattern, view, K, dist, rvec, tvec) for view, rvec, tvec in zip(views, rvecs, tvecs)]
    return Fit(
        K=K,
        dist=dist.ravel(),
        rms=float(rms),
        K_std=std_intrinsics.ravel()[:4],
        rotations=[cv2.Rodrigues(rvec)[0] for rvec in rvecs],
        view_rms=np.asarray(per_view).ravel(),
        view_max=np.array([e.max() for e in errors]),
    )


def _corner_errors(
    pattern: Pattern, view: View, K: np.ndarray, dist: np.ndarray, rvec: np.ndarray, tvec: np.ndarray
) -> np.ndarray:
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


def average_degrees_per_pixel(angles: np.ndarray, shifts: np.ndarray, image_size: tuple[int, int]) -> DegreesPerPixel:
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


def build_calibration(
    views: Sequence[View],
    pattern: Pattern,
    image_size: tuple[int, int],
    *,
    rig_id: str,
    source: str,
    skipped: Sequence[str] = (),
) -> Calibration:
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
        "degrees_per_pixel_from_K": [
            math.degrees(math.atan(1.0 / fit.K[0, 0])),
            math.degrees(math.atan(1.0 / fit.K[1, 1])),
        ],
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
    return Calibration(
        K=fit.K,
        image_size=image_size,
        dist=fit.dist,
        degrees_per_pixel=(thesis.x, thesis.y) if measured else None,
        rms=fit.rms,
        rig_id=rig_id,
        date=now,
        extra=extra,
    )


def _per_view_table(views: Sequence[View], fit: Fit, rotations: np.ndarray, shifts: np.ndarray) -> list[dict]:
    rows = []
    for i, view in enumerate(views):
        row = {
            "name": view.name,
            "rms_px": round(float(fit.view_rms[i]), 4),
            "max_px": round(float(fit.view_max[i]), 4),
            "shift_px": [round(float(s), 2) for s in shifts[i]],
            "rotation_deg": [round(float(a), 4) for a in rotations[i]],
        }
        if view.pose is not None:
            row["pan"], row["tilt"] = view.pose
        rows.append(row)
    return rows


def calibrate_images(
    folder: str | Path, pattern: Pattern, *, rig_id: str = "unknown", progress: Progress = no_progress
) -> Calibration:
    """The calibration from a folder of chessboard photos."""
    frames = read_images(image_files(folder), progress)
    views, missing = detect_views(frames, pattern, str(folder), progress)
    height, width = frames[0][1].shape[:2]
    return build_calibration(
        views, pattern, (width, height), rig_id=rig_id, source=f"images:{Path(folder).resolve()}", skipped=missing
    )
