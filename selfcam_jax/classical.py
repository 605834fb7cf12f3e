"""The rule-based policy: find the plant, centre it, zoom to frame it whole.

It is the baseline the thesis asked for in its future work, and the fallback
of the nightly run when a learned model misbehaves:

1. Saliency from the excess-green vegetation index (2g − r − b on chromatic
   coordinates), thresholded by Otsu's method; where nothing green is found,
   the spectral-residual saliency of Hou & Zhang (2007) instead.
2. Nearby leaves are merged into plants (their boxes are grown together), and the plant
   whose area, weighted by closeness to the image centre, is largest is the
   subject: the stored position points roughly at it.
3. The offset of its bounding-box centre gives (dx, dy); its extent gives the
   zoom level that frames it (rig.zoom.framing_level, the same rule the
   simulator's truth uses). It zooms only once the subject is near the centre
   (the thesis's gate on zoom labels) and zooms out when the subject is cut off.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rig.zoom import clamp_level, framing_level
from selfcam_jax.action import Action, DeadBands

WORK_WIDTH = 320  # the analysis runs on a downscaled copy: faster, and noise-robust


@dataclass(frozen=True)
class ClassicalConfig:
    min_green_share: float = 0.001  # below this share of green pixels, fall back to spectral residual
    green_hues: tuple[int, int] = (22, 78)  # OpenCV hue units (degrees / 2)
    min_saturation: int = 50
    min_value: int = 40
    min_exg: float = 0.15  # pale green surfaces (trays, walls) sit around 0.1
    border_penalty: float = 0.02  # regions cut by the frame edge are mostly background surfaces
    centre_sigma: float = 0.25  # the centre weighting, in half-widths: the stored position is close
    min_area: float = 0.0005  # smaller regions (share of the frame) are specks of noise
    grow_fraction: float = 0.02  # leaves this close (share of the width) to the plant belong to it
    zoom_gate: tuple[float, float] = (0.25, 0.5)  # zoom only when |dx|, |dy| are below these
    overflow_extent: float = 0.5  # a region cut by the edge overflows the frame if at least this large
    fill: float = 0.72  # a little under the framing rule's 0.8: the mask misses faint leaf edges


@dataclass(frozen=True)
class Subject:
    """The chosen region in normalised terms: bbox centre offset and extent."""

    dx: float
    dy: float
    extent_w: float
    extent_h: float
    cut_off: bool  # touches the frame edge, so its extent is not all seen
    source: str  # "vegetation" or "spectral-residual"


class ClassicalPolicy:
    name = "classical"
    model_id = "classical-exg-v1"

    # Framing is judged to a level either way: a one-level zoom step would
    # chase the segmentation's noise, so it is inside the dead-band.
    def __init__(self, config: ClassicalConfig = ClassicalConfig(), bands: DeadBands = DeadBands(zoom=1)):
        self.config = config
        self.bands = bands

    def __call__(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Action:
        level = 0 if zoom_level is None else zoom_level
        subject = find_subject(frame_bgr, self.config)
        if subject is None:
            return Action.from_offsets(0.0, 0.0, 0, self.bands, saliency_found=False)
        return Action.from_offsets(subject.dx, subject.dy, self._zoom_step(subject, level), self.bands)

    def _zoom_step(self, subject: Subject, level: int) -> int:
        if subject.cut_off:
            return clamp_level(level - 2) - level
        gate_x, gate_y = self.config.zoom_gate
        if abs(subject.dx) > gate_x or abs(subject.dy) > gate_y:
            return 0
        return framing_level(subject.extent_w, subject.extent_h, level, self.config.fill) - level


def find_subject(frame_bgr: np.ndarray, config: ClassicalConfig = ClassicalConfig()) -> Subject | None:
    small = normalise_exposure(_downscale(frame_bgr))
    strength = excess_green(small)
    mask, source = vegetation_mask(small, config), "vegetation"
    if np.count_nonzero(mask) < config.min_green_share * mask.size:
        mask, source = spectral_residual_mask(small), "spectral-residual"
        strength = np.ones(mask.shape, np.float32)
    box = _best_region(mask, strength, config)
    if box is None:
        return None
    x, y, w, h = box
    height, width = mask.shape
    return Subject(dx=((x + w / 2) - width / 2) / (width / 2), dy=-((y + h / 2) - height / 2) / (height / 2),
                   extent_w=w / width, extent_h=h / height,
                   cut_off=_overflows(x, w, width, config.overflow_extent) or
                   _overflows(y, h, height, config.overflow_extent), source=source)


def _overflows(start: int, size: int, frame: int, least: float) -> bool:
    """A region runs out of the frame along an axis when it touches an edge
    and is large along it; a small region at the edge is a neighbour's leaf or
    a speck, not a plant too big for the frame."""
    return (start <= 0 or start + size >= frame) and size >= least * frame


def excess_green(image_bgr: np.ndarray) -> np.ndarray:
    """The excess-green index 2g − r − b on chromatic coordinates, in [−1, 2]."""
    pixels = image_bgr.astype(np.float32)
    total = pixels.sum(axis=2) + 1e-6
    b, g, r = (pixels[..., i] / total for i in range(3))
    exg = 2 * g - r - b
    exg[total < 40] = 0  # too dark to judge colour
    return exg


def vegetation_mask(image_bgr: np.ndarray, config: ClassicalConfig = ClassicalConfig()) -> np.ndarray:
    """uint8 0/255 mask of vegetation: green hues (yellow-green to blue-green,
    light or dark) that are saturated enough not to be a grey surface, and with
    some excess green so that cyan and teal objects stay out."""
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
    hue_low, hue_high = config.green_hues
    hue_ok = (hsv[..., 0] >= hue_low) & (hsv[..., 0] <= hue_high)
    vivid = (hsv[..., 1] >= config.min_saturation) & (hsv[..., 2] >= config.min_value)
    mask = (hue_ok & vivid & (excess_green(image_bgr) > config.min_exg)).astype(np.uint8) * 255
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))


def spectral_residual_mask(image_bgr: np.ndarray) -> np.ndarray:
    """Hou & Zhang's spectral residual saliency, thresholded at 3× its mean."""
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    small = cv2.resize(gray, (64, max(1, round(64 * gray.shape[0] / gray.shape[1]))), interpolation=cv2.INTER_AREA)
    spectrum = np.fft.fft2(small)
    log_amplitude = np.log(np.abs(spectrum) + 1e-6)
    residual = log_amplitude - cv2.blur(log_amplitude, (3, 3))
    saliency = np.abs(np.fft.ifft2(np.exp(residual + 1j * np.angle(spectrum)))) ** 2
    saliency = cv2.GaussianBlur(saliency.astype(np.float32), (0, 0), 2.5)
    saliency = cv2.resize(saliency, (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_LINEAR)
    return (saliency > 3 * saliency.mean()).astype(np.uint8) * 255


def _best_region(mask: np.ndarray, strength: np.ndarray,
                 config: ClassicalConfig) -> tuple[int, int, int, int] | None:
    """The bounding box of the component with the most saliency (summed
    ``strength``), weighted by closeness to the centre and whether it is cut off."""
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return None
    height, width = mask.shape
    mass = np.bincount(labels.ravel(), weights=np.clip(strength, 0, None).ravel(), minlength=count)[1:]
    offsets = (centroids[1:] - [width / 2, height / 2]) / [width / 2, height / 2]
    weight = np.exp(-(offsets ** 2).sum(axis=1) / (2 * config.centre_sigma ** 2))
    x, y, w, h = (stats[1:, i] for i in range(4))
    cut = (x <= 0) | (y <= 0) | (x + w >= width) | (y + h >= height)
    big_enough = stats[1:, cv2.CC_STAT_AREA] >= config.min_area * width * height
    scores = mass * weight * np.where(cut, config.border_penalty, 1.0) * big_enough
    best = int(np.argmax(scores))
    if not big_enough[best]:
        return None
    # Specks of noise never join a plant, nor do background surfaces cut by the
    # frame edge join a plant that is not.
    joinable = big_enough & (~cut | cut[best])
    return _grow(stats[1:, :4], best, config.grow_fraction * width, joinable)


def _grow(boxes: np.ndarray, seed: int, margin: float, joinable: np.ndarray) -> tuple[int, int, int, int]:
    """Union the seed's box with every joinable box within ``margin`` of it,
    repeatedly: the leaves of one plant, seen close up, lie apart but near each other."""
    x0, y0 = boxes[seed, 0], boxes[seed, 1]
    x1, y1 = x0 + boxes[seed, 2], y0 + boxes[seed, 3]
    taken = ~joinable
    taken[seed] = True
    while True:
        near = (~taken & (boxes[:, 0] - margin <= x1) & (boxes[:, 0] + boxes[:, 2] + margin >= x0)
                & (boxes[:, 1] - margin <= y1) & (boxes[:, 1] + boxes[:, 3] + margin >= y0))
        if not near.any():
            return int(x0), int(y0), int(x1 - x0), int(y1 - y0)
        taken |= near
        x0, y0 = min(x0, boxes[near, 0].min()), min(y0, boxes[near, 1].min())
        x1 = max(x1, (boxes[near, 0] + boxes[near, 2]).max())
        y1 = max(y1, (boxes[near, 1] + boxes[near, 3]).max())


def normalise_exposure(image_bgr: np.ndarray) -> np.ndarray:
    """Grey-world white balance, then a gain that puts the 98th percentile of
    brightness at 230: colour thresholds then mean the same under dim, bright or
    tinted light. The balance is held to ±25 % per channel, so a frame filled
    by a green plant is not turned grey."""
    pixels = image_bgr.astype(np.float32)
    means = pixels.reshape(-1, 3).mean(axis=0) + 1e-3
    pixels *= np.clip(means.mean() / means, 0.8, 1.25)
    bright = np.percentile(pixels.max(axis=2), 98) + 1e-3
    return np.clip(pixels * (230.0 / bright), 0, 255).astype(np.uint8)


def _downscale(frame_bgr: np.ndarray) -> np.ndarray:
    height, width = frame_bgr.shape[:2]
    if width <= WORK_WIDTH:
        return frame_bgr
    return cv2.resize(frame_bgr, (WORK_WIDTH, round(height * WORK_WIDTH / width)), interpolation=cv2.INTER_AREA)
