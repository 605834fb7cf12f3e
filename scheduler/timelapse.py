"""A registered time-lapse of one plant (``selfcam report --plant ID``): every
night's image brought to one scale and one place, written as an animated GIF,
an MP4 and a strip of thumbnails with the nights' dates under them.

Alignment, per image:

1. Scale, from the sidecar: a level-n image shows (1 − n/20) of the sensor's
   width, so one of its pixels covers ``window_fraction(zoom) × sensor_width /
   image_width`` pixels at zoom level 0 (docs/conventions.md, Zoom levels).
   Every frame gets the same level-0 pixels per frame pixel, so the plant's
   growth shows as growth, whatever zoom each night imaged it at.
2. Centre: the plant mask's centroid (``scheduler.growth.plant_mask``) goes to
   the frame centre; the image centre does when no plant is found, as the rig
   pointed there. Pan and tilt are not used: the sidecar names its calibration
   but does not carry its degrees per pixel, and the rig centred the plant.
   This is the pose-only alignment.
3. Registration: the pose-aligned frame is matched to the previous aligned
   frame by ECC (OpenCV's ``findTransformECC``) for a rotation and a shift, on
   the pixels both frames show. The scale stays the one the zoom gave: a
   growing plant would otherwise read as a zoom, and the time-lapse would hide
   its growth. A registration that does not converge, matches poorly, or turns
   or moves the frame implausibly far is tried again against the last frame
   that did register (a night the rig framed something else must not break
   the chain); failing that too, it is logged and the frame keeps its
   pose-only alignment.

The first frame is the reference: the series is held where its plant's
centroid put it.
"""

from __future__ import annotations

import io
import logging
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from tqdm import tqdm

from rig.files import atomic_write_bytes, atomic_write_image
from rig.zoom import window_fraction
from scheduler.growth import Capture, load_series, normalise, plant_mask
from scheduler.report import REPORTS_FOLDER
from validation.problems import BadInput, Problem, bad_input

log = logging.getLogger(__name__)

FRAME_SIZE = 320  # side of the square time-lapse frame, pixels (even: MP4 encoders want even sizes)
THUMB_SIZE = 128  # side of a thumbnail in the strip
LABEL_HEIGHT = 22  # the band under each thumbnail holding its night's date
GIF_FRAME_MS = 500
MP4_FPS = 2
MP4_CODEC = "mp4v"
PROGRESS_FROM = 6  # a progress bar for series longer than this
MAX_SHIFT = 0.2  # share of the frame: a registration moving farther has locked onto something else
MIN_CORRELATION = 0.5  # ECC's correlation coefficient below which two nights' frames are not one scene
MAX_TURN_DEG = 5.0  # the head pans and tilts; images turn by a degree or two at most
ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
ECC_SMOOTHING = 5  # Gaussian kernel ECC blurs both frames with: soil texture is noise at this scale
EDGE_MARGIN = 4  # pixels dropped along the edge of what a frame shows, where interpolation mixes in padding


@dataclass(frozen=True)
class Frame:
    capture: Capture
    image: np.ndarray  # FRAME_SIZE × FRAME_SIZE BGR; black where the image did not reach
    shown: np.ndarray  # uint8 mask, 255 where the image reaches
    warp: np.ndarray  # 2×3 affine map from the image's pixels to the frame's
    alignment: str  # "reference" (the first frame), "registered", or "pose" (registration failed)


def level0_per_pixel(capture: Capture, image_width: int) -> float:
    """How many level-0 pixels one pixel of the image covers (width and height alike)."""
    return window_fraction(capture.zoom) * (capture.sensor_width or image_width) / image_width


def frame_scale(series: list[Capture], shapes: list[tuple[int, int]], size: int) -> float:
    """Level-0 pixels per frame pixel, common to the series: the frame spans
    the short side of the widest view, so the plant at its largest fits."""
    return max(min(h, w) * level0_per_pixel(c, w) for c, (h, w) in zip(series, shapes, strict=True)) / size


def pose_warp(capture: Capture, image: np.ndarray, scale: float, size: int) -> np.ndarray:
    """The image scaled to ``scale`` level-0 pixels per frame pixel, the plant's
    centroid (the image centre without one) on the frame centre."""
    height, width = image.shape[:2]
    k = level0_per_pixel(capture, width) / scale
    moments = cv2.moments(plant_mask(image), binaryImage=True)
    if moments["m00"] > 0:
        cx, cy = moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]
    else:
        cx, cy = (width - 1) / 2, (height - 1) / 2
    centre = (size - 1) / 2
    return np.array([[k, 0.0, centre - k * cx], [0.0, k, centre - k * cy]])


def warped(image: np.ndarray, warp: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The frame and the mask (uint8 0/255) of the pixels the image reaches."""
    frame = cv2.warpAffine(image, warp, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    shown = np.full(image.shape[:2], 255, np.uint8)
    return frame, cv2.warpAffine(shown, warp, (size, size), flags=cv2.INTER_NEAREST, borderValue=0)


class NoRegistration(Exception):
    """ECC did not converge, or what it found is not a real movement of the rig."""


def register(reference: np.ndarray, moving: np.ndarray, overlap: np.ndarray) -> np.ndarray:
    """The 2×3 rotation and shift ``W`` with ``moving(W·x) ≈ reference(x)``
    over ``overlap`` (uint8 mask of the pixels both frames show). Raises
    NoRegistration when ECC does not converge, matches poorly, or finds a turn
    or shift too large to be real."""
    mask = cv2.erode(overlap, np.ones((2 * EDGE_MARGIN + 1,) * 2, np.uint8))
    try:
        correlation, warp = cv2.findTransformECC(
            _grey(reference),
            _grey(moving),
            np.eye(2, 3, dtype=np.float32),
            cv2.MOTION_EUCLIDEAN,
            ECC_CRITERIA,
            mask,
            ECC_SMOOTHING,
        )
    except cv2.error as error:
        raise NoRegistration(f"ECC did not converge ({error.err})") from None
    turn = math.degrees(math.atan2(warp[1, 0], warp[0, 0]))
    shift = float(np.hypot(*warp[:, 2]))
    if correlation < MIN_CORRELATION or abs(turn) > MAX_TURN_DEG or shift > MAX_SHIFT * reference.shape[1]:
        raise NoRegistration(
            f"ECC found correlation {correlation:.2f}, a turn of {turn:.1f}° and a shift of {shift:.0f} px"
        )
    return warp.astype(np.float64)


def _grey(frame: np.ndarray) -> np.ndarray:
    """Exposure-normalised grey levels: ECC is blind to gain and offset but not to a tinted lamp."""
    return cv2.cvtColor(normalise(frame), cv2.COLOR_BGR2GRAY).astype(np.float32)


def then(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The 2×3 affine map applying ``first``, then ``second``."""
    return (np.vstack([second, [0, 0, 1]]) @ np.vstack([first, [0, 0, 1]]))[:2]


def aligned_frames(series: list[Capture], size: int = FRAME_SIZE) -> list[Frame]:
    """Every capture of one plant, aligned as the module describes, in the series' order."""
    images = [_read(capture) for capture in series]
    scale = frame_scale(series, [image.shape[:2] for image in images], size)
    frames: list[Frame] = []
    nights = tqdm(
        zip(series, images, strict=True),
        total=len(series),
        desc=f"aligning {series[0].plant_id}",
        unit="night",
        leave=False,
        disable=len(series) <= PROGRESS_FROM,
    )
    for capture, image in nights:
        warp = pose_warp(capture, image, scale, size)
        frame, shown = warped(image, warp, size)
        alignment = "reference"
        if frames:
            try:
                warp = then(warp, cv2.invertAffineTransform(_register_to_series(frames, frame, shown)))
                frame, shown = warped(image, warp, size)
                alignment = "registered"
            except NoRegistration as why:
                log.warning("%s: %s; the frame keeps its pose-only alignment", capture.image, why)
                alignment = "pose"
        frames.append(Frame(capture, frame, shown, warp, alignment))
    return frames


def _register_to_series(frames: list[Frame], frame: np.ndarray, shown: np.ndarray) -> np.ndarray:
    """Registered to the previous frame or, failing that, to the last frame
    that registered: one night the rig framed something else does not break
    the chain, and a scene that changed for good starts a new one."""
    previous = frames[-1]
    anchor = next(f for f in reversed(frames) if f.alignment != "pose")
    try:
        return register(previous.image, frame, cv2.bitwise_and(previous.shown, shown))
    except NoRegistration:
        if anchor is previous:
            raise
    return register(anchor.image, frame, cv2.bitwise_and(anchor.shown, shown))


def _read(capture: Capture) -> np.ndarray:
    image = cv2.imread(str(capture.image))
    if image is None:
        raise bad_input(capture.image, "cannot be read as an image", item=capture.plant_id)
    return image


def plant_series(captures: str | Path, plant_id: str) -> list[Capture]:
    """The plant's captures, one a night; bad input when there is no manifest,
    no such plant, or an image the manifest lists is gone."""
    captures = Path(captures)
    manifest = captures / "manifest.csv"
    if not manifest.is_file():
        raise bad_input(manifest, "no manifest: not a captures folder (selfcam night writes one)", key="--captures")
    everything = load_series(captures)
    series = [capture for capture in everything if capture.plant_id == plant_id]
    if not series:
        known = sorted({capture.plant_id for capture in everything})
        raise bad_input(
            manifest,
            f"no images of this plant; plants with images: {', '.join(known) or 'none'}",
            key="--plant",
            value=plant_id,
        )
    missing = [
        Problem(
            str(manifest), "the image is missing", item=plant_id, key="image", value=str(c.image.relative_to(captures))
        )
        for c in series
        if not c.image.is_file()
    ]
    if missing:
        raise BadInput(missing)
    return series


def write_timelapse(captures: str | Path, plant_id: str, out_dir: str | Path | None = None) -> dict[str, Path]:
    """The plant's GIF, MP4 and strip in ``out_dir`` (default: the captures'
    reports folder); returns their paths by kind. The MP4 is left out, with a
    warning, where OpenCV has no MP4 encoder. The names hold no '_', so
    PlantCV's filename parser skips the strip when it reads the captures."""
    out_dir = Path(out_dir) if out_dir else Path(captures) / REPORTS_FOLDER
    frames = aligned_frames(plant_series(captures, plant_id))
    paths = {
        "gif": out_dir / f"{plant_id}-timelapse.gif",
        "mp4": out_dir / f"{plant_id}-timelapse.mp4",
        "strip": out_dir / f"{plant_id}-timelapse-strip.png",
    }
    write_gif(paths["gif"], frames)
    atomic_write_image(paths["strip"], strip(frames))
    if not write_mp4(paths["mp4"], frames):
        del paths["mp4"]
    return paths


def write_gif(path: Path, frames: list[Frame]) -> None:
    pictures = [Image.fromarray(cv2.cvtColor(frame.image, cv2.COLOR_BGR2RGB)) for frame in frames]
    buffer = io.BytesIO()
    pictures[0].save(buffer, format="GIF", save_all=True, append_images=pictures[1:], duration=GIF_FRAME_MS, loop=0)
    atomic_write_bytes(path, buffer.getvalue())


def write_mp4(path: Path, frames: list[Frame]) -> bool:
    """Whether it was written: False, with a warning, when the codec is missing.
    OpenCV writes only to a named file, so it is encoded in a temporary folder
    and then written into place atomically."""
    height, width = frames[0].image.shape[:2]
    with tempfile.TemporaryDirectory() as folder:
        encoded = Path(folder) / path.name
        writer = cv2.VideoWriter(str(encoded), cv2.VideoWriter.fourcc(*MP4_CODEC), MP4_FPS, (width, height))
        if not writer.isOpened():
            log.warning(
                "%s: OpenCV cannot encode %r video here; no MP4 written (the GIF and strip are)", path, MP4_CODEC
            )
            return False
        for frame in frames:
            writer.write(frame.image)
        writer.release()
        atomic_write_bytes(path, encoded.read_bytes())
    return True


def strip(frames: list[Frame], thumb: int = THUMB_SIZE) -> np.ndarray:
    """One row of thumbnails, each night's date under its own."""
    sheet = np.full((thumb + LABEL_HEIGHT, thumb * len(frames), 3), 255, np.uint8)
    for index, frame in enumerate(frames):
        x = index * thumb
        sheet[:thumb, x : x + thumb] = cv2.resize(frame.image, (thumb, thumb), interpolation=cv2.INTER_AREA)
        label = frame.capture.night.isoformat()
        (text_width, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        origin = (x + (thumb - text_width) // 2, thumb + LABEL_HEIGHT - 7)
        cv2.putText(sheet, label, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet
