"""The rule-based policy: find the plant, centre it, zoom to frame it whole.

It is the baseline the thesis asked for in its future work, and the fallback
of the nightly run when a learned model misbehaves:

1. Plant pixels: the excess-green vegetation index (2g − r − b on
   chromatic coordinates) on green, saturated pixels (green with the
   frame's white balance and without it, so a tinted bench does not turn
   green), grown by hysteresis into fainter green pixels that touch them,
   with the balance or without it, so thin leaves, leaf edges and pale
   leaves that the balance washes to white stay whole. Given a fitted
   plant-pixel classifier instead (``pixels``, ``selfcam_jax.plant_pixels``),
   the pixels it is sure of are grown into those it finds likely. Where
   nothing is found, the spectral-residual saliency of Hou & Zhang (2007).
2. Green regions that are not plants are dropped by their shape, texture and
   colour: a box-like region that fills its rotated rectangle (a tray, a mat,
   a colour card's patch), a smooth, convex blob (a lime, a green ball, a
   plastic lid) and a large region flat on most of its pixels (a green sheet
   or backdrop) are not leaves.
3. Nearby leaves are merged into plants (dilated together), and the subject
   is the plant nearest the image centre: the camera starts at the stored
   position, which points at the plant, so a bigger or greener neighbour is
   not the subject. A smaller oblong region that points at the subject
   across a gap is its leaf too: zoomed in, the mask loses a rosette's long
   pale leaf stalks, and the leaves beyond them would be left out of its box.
4. The offset of its bounding-box centre gives (dx, dy); its extent gives the
   zoom level that frames it (rig.zoom.framing_level, the same rule the
   simulator's truth uses). It zooms in only once the subject is near the
   centre (the thesis's gate on zoom labels), and zooms out whenever the
   subject's pixels touch the frame's edge, so it does not end on a cut plant.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from rig.zoom import clamp_level, framing_level
from selfcam_jax.action import Action, DeadBands

if TYPE_CHECKING:  # plant_pixels builds on this module's excess-green index
    from selfcam_jax.plant_pixels import PlantPixels

# The analysis runs on a downscaled copy: faster, and noise-robust. 640 px and
# not less: a grass blade 3–4 px wide in a 1280-px frame blends into the
# bench at 320 px, and the box then misses the plant's outer leaves.
WORK_WIDTH = 640
SURFACE_BLUR_PX = 1.5  # flatness is judged at this scale: above a camera's noise, below a leaf's veins


@dataclass(frozen=True)
class ClassicalConfig:
    min_green_share: float = 0.001  # below this share of green pixels, fall back to spectral residual
    green_hues: tuple[int, int] = (22, 78)  # OpenCV hue units (degrees / 2)
    min_saturation: int = 50
    min_value: int = 40
    min_exg: float = 0.15  # pale green surfaces (trays, walls) sit around 0.1
    faint_exg: float = 0.06  # hysteresis: fainter green joined to a plant (thin leaves, blended edges)
    faint_saturation: int = 25
    faint_contrast: float = 0.04  # ... and at least this much greener than the median around it
    washed_value: int = 100  # faint green as the light came joins only this bright (HSV value)
    min_area: float = 0.0005  # smaller regions (share of the frame) are specks of noise
    grow_fraction: float = 0.01  # leaves this close (share of the width) to the plant belong to it
    leaf_elongation: float = 1.5  # a region this many times as long as it is wide points somewhere, as a leaf does
    leaf_reach: float = 0.6  # ... and is the subject's leaf if it points at it within this share of its length
    max_leaf_reach: float = 0.06  # ... and at most this share of the width, and is smaller than it
    body_share: float = 0.002  # a plant is as near the centre as this many of its pixels (share of the frame)
    zoom_gate: tuple[float, float] = (0.25, 0.5)  # zoom only when |dx|, |dy| are below these
    edge_zoom_out: int = 2  # levels out per step while the subject touches the frame's edge
    fill: float = 0.72  # a little under the framing rule's 0.8: the mask misses faint leaf edges
    # Green non-plants (judged on regions of at least shape_area of the frame):
    shape_area: float = 0.002
    max_rect_fill: float = 0.86  # leaves never fill their rotated bounding rectangle this well
    min_core_share: float = 0.25  # a box-like or smooth part at most this share of a plant is its leaf
    max_solidity: float = 0.93  # ... nor their convex hull, unless textured like a leaf
    min_texture: float = 0.05  # leaf-like texture: mean gradient over mean brightness
    max_hollowness: float = 2.0  # a region whose outline holds this many times its area is a ring
    surface_area: float = 0.05  # a region this large (share of the frame) ...
    surface_flatness: float = 0.03  # ... flat on most of its pixels (median gradient over brightness) is a sheet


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
    """``pixels``: a fitted plant-pixel classifier that finds the plant's
    pixels (``selfcam_jax.plant_pixels``); None, the default: the colour
    thresholds of ``config``."""

    name = "classical"

    # Framing is judged to a level either way: a one-level zoom step would
    # chase the segmentation's noise, so it is inside the dead-band.
    def __init__(
        self,
        config: ClassicalConfig = ClassicalConfig(),
        bands: DeadBands = DeadBands(zoom=1),
        pixels: PlantPixels | None = None,
    ):
        self.config = config
        self.bands = bands
        self.pixels = pixels
        # named in every sidecar: a new version whenever what it frames changes
        self.model_id = f"classical-{pixels.model_id}" if pixels is not None else "classical-exg-v6"

    def __call__(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Action:
        level = 0 if zoom_level is None else zoom_level
        subject = find_subject(frame_bgr, self.config, self.pixels, level)
        if subject is None:
            return Action.from_offsets(0.0, 0.0, 0, self.bands, saliency_found=False)
        dz = self._zoom_step(subject, level)
        if subject.cut_off and dz < 0:
            # Past the zoom dead-band on purpose: a cut plant is never "framed".
            return Action.from_offsets(subject.dx, subject.dy, min(dz, -(self.bands.zoom + 1)), self.bands)
        return Action.from_offsets(subject.dx, subject.dy, dz, self.bands)

    def _zoom_step(self, subject: Subject, level: int) -> int:
        if subject.cut_off:
            return clamp_level(level - self.config.edge_zoom_out) - level
        gate_x, gate_y = self.config.zoom_gate
        if abs(subject.dx) > gate_x or abs(subject.dy) > gate_y:
            return 0
        return framing_level(subject.extent_w, subject.extent_h, level, self.config.fill) - level


@dataclass(frozen=True)
class SubjectPixels:
    """What the policy sees in a frame, at its working size (``WORK_WIDTH`` across)."""

    mask: np.ndarray  # uint8 0/255: every plant pixel found (or the spectral-residual fallback's)
    region: np.ndarray | None  # bool: the subject plant's pixels; None when there is none
    source: str  # "vegetation" or "spectral-residual"


def subject_pixels(
    frame_bgr: np.ndarray,
    config: ClassicalConfig = ClassicalConfig(),
    pixels: PlantPixels | None = None,
    zoom_level: int = 0,
) -> SubjectPixels:
    """The plant mask of a frame and, within it, the plant nearest the centre.
    ``pixels`` and ``zoom_level``: as for ``plant_mask``."""
    small, as_it_came = working_copies(frame_bgr)
    mask, source = plant_mask(small, config, as_it_came, pixels, zoom_level), "vegetation"
    if np.count_nonzero(mask) < config.min_green_share * mask.size:
        mask, source = spectral_residual_mask(small), "spectral-residual"
    return SubjectPixels(mask, nearest_plant(mask, config), source)


def find_subject(
    frame_bgr: np.ndarray,
    config: ClassicalConfig = ClassicalConfig(),
    pixels: PlantPixels | None = None,
    zoom_level: int = 0,
) -> Subject | None:
    found = subject_pixels(frame_bgr, config, pixels, zoom_level)
    region, source = found.region, found.source
    if region is None:
        return None
    height, width = region.shape
    x0, y0, x1, y1 = region_box(region)
    cut = bool(x0 <= 0 or y0 <= 0 or x1 >= width or y1 >= height)
    return Subject(
        dx=((x0 + x1) / 2 - width / 2) / (width / 2),
        dy=-((y0 + y1) / 2 - height / 2) / (height / 2),
        extent_w=(x1 - x0) / width,
        extent_h=(y1 - y0) / height,
        cut_off=cut,
        source=source,
    )


def region_box(region: np.ndarray) -> tuple[int, int, int, int]:
    """The bounding box (x0, y0, x1, y1) of a non-empty boolean region, in its
    pixels, x1 and y1 one past its last column and row."""
    ys, xs = np.nonzero(region)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def excess_green(image_bgr: np.ndarray) -> np.ndarray:
    """The excess-green index 2g − r − b on chromatic coordinates, in [−1, 2]."""
    # whole planes, split before the conversion: far faster than reducing along the last axis
    b, g, r = (plane.astype(np.float32) for plane in cv2.split(image_bgr))
    total = b + g + r
    exg = (2 * g - r - b) / (total + 1e-6)
    exg[total < 40] = 0  # too dark to judge colour
    return exg


def vegetation_mask(
    image_bgr: np.ndarray, config: ClassicalConfig = ClassicalConfig(), exg: np.ndarray | None = None
) -> np.ndarray:
    """uint8 0/255 mask of vegetation: green hues (yellow-green to blue-green,
    light or dark) that are saturated enough not to be a grey surface, and with
    some excess green so that cyan and teal objects stay out. ``exg``: the
    image's ``excess_green``, where the caller has it already."""
    exg = excess_green(image_bgr) if exg is None else exg
    return _vegetation(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV), exg, config)


def _vegetation(hsv: np.ndarray, exg: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    mask = (_green_hsv(hsv, config.min_saturation, config) & (exg > config.min_exg)).astype(np.uint8) * 255
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))


def _green_hsv(hsv: np.ndarray, min_saturation: int, config: ClassicalConfig) -> np.ndarray:
    """Boolean: a green hue, at least ``min_saturation`` saturated and
    ``min_value`` bright (darker, the sensor's noise alone makes a pixel's colour)."""
    hue_low, hue_high = config.green_hues
    hue = hsv[..., 0]
    return (hue >= hue_low) & (hue <= hue_high) & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= config.min_value)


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


def plant_mask(
    image_bgr: np.ndarray,
    config: ClassicalConfig = ClassicalConfig(),
    unbalanced: np.ndarray | None = None,
    pixels: PlantPixels | None = None,
    zoom_level: int = 0,
) -> np.ndarray:
    """The vegetation mask grown by hysteresis into faint green that touches it,
    with the green regions that are not plants removed.

    ``pixels``: a fitted plant-pixel classifier, which then picks the anchors
    and the pixels that join them, from both copies of the frame (``unbalanced``
    is then required) at the rig's ``zoom_level``; the colour thresholds below
    are for ``pixels`` None. The shape checks that follow are the same.

    ``unbalanced``: the
    same frame without the white balance. A pixel then anchors the mask only
    where it is green in both: a grey-world balance turns the soil green on a
    red bench, and a green light turns a grey bench green, but a leaf is green
    either way. Faint green joins from either frame: before a dark wall, over
    a yellow bench, the balance turns a grass's pale outer leaves cyan-white,
    green only as the light came. From that frame only bright pixels join:
    darker, their faint green is the sensor's noise (along a brown pot rim's
    inner edge, a chain of such specks joined the leaves). A faint pixel must
    stand out from what is around it, so a bench tinted green by the light
    does not join."""
    if pixels is not None:
        if unbalanced is None:
            raise ValueError("plant_mask: the plant-pixel classifier needs the frame without its white balance too")
        strong, faint = pixels.candidates(image_bgr, unbalanced, zoom_level)
        return _plants_kept(strong, faint, image_bgr, config)
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
    exg = excess_green(image_bgr)
    strong = _vegetation(hsv, exg, config)
    faint = _faint(hsv, exg, config)
    if unbalanced is not None:
        hsv_as_it_came, exg_as_it_came = cv2.cvtColor(unbalanced, cv2.COLOR_BGR2HSV), excess_green(unbalanced)
        strong &= _vegetation(hsv_as_it_came, exg_as_it_came, config)  # green under the light as it came, too
        # a pale leaf that the balance washes to white is faint green as the light came
        bright = hsv_as_it_came[..., 2] >= config.washed_value  # a darker pixel's faint colour is the noise's
        faint |= _faint(hsv_as_it_came, exg_as_it_came, config) & bright
    return _plants_kept(strong > 0, faint, image_bgr, config)


def _plants_kept(strong: np.ndarray, faint: np.ndarray, image_bgr: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """The faint pixels connected to a strong one (hysteresis), less the
    regions whose shape says they are made objects."""
    count, found = cv2.connectedComponents((faint | strong).astype(np.uint8), connectivity=8)
    labels = np.asarray(found, np.int32)
    anchored = np.zeros(count, bool)
    anchored[np.unique(labels[strong])] = True
    anchored[0] = False
    return _drop_made_cores(_drop_non_plants(anchored[labels].astype(np.uint8) * 255, image_bgr, config), config)


def _faint(hsv: np.ndarray, exg: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """Boolean: faint green that stands out from its surroundings. A thin leaf
    does; a pale green bench or wall (as faint, but everywhere) does not."""
    return (
        _green_hsv(hsv, config.faint_saturation, config)
        & (exg > config.faint_exg)
        & (exg > local_median(exg) + config.faint_contrast)
    )


def local_median(exg: np.ndarray) -> np.ndarray:
    """The median excess green around each pixel, over 1/40 of the width."""
    exg_u8 = np.clip(exg * 255, 0, 255).astype(np.uint8)
    return cv2.medianBlur(exg_u8, 2 * max(1, exg.shape[1] // 40) + 1).astype(np.float32) / 255


def _drop_made_cores(mask: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """Cut box-like solid parts out of a region: a green pot or tray that a
    stem or leaf touches joins the plant's region, but its solid core (what
    survives an opening wider than any leaf is thin) still fills its rotated
    rectangle, which a rosette's round core does not. A core that is only a
    small share of its plant (leaves within the grow margin) is one of its
    leaves, however oblong."""
    side = 2 * max(1, mask.shape[1] // 128) + 1
    core = cv2.morphologyEx(mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side)))
    _, found, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
    labels = np.asarray(found, np.int32)
    plants = _plants(mask, config)
    plant_areas = np.bincount(plants[mask > 0], minlength=int(plants.max()) + 1)
    made = np.zeros(mask.shape, np.uint8)
    for index in np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= config.shape_area * mask.size)[1:]:
        pixels = labels == index
        area = stats[index, cv2.CC_STAT_AREA]
        (_, _), (rw, rh), _ = cv2.minAreaRect(cv2.findNonZero(pixels.astype(np.uint8)))
        plant_area = plant_areas[np.bincount(plants[pixels]).argmax()]
        if area >= config.max_rect_fill * rw * rh and area >= config.min_core_share * plant_area:
            made[pixels] = 255
    if not made.any():
        return mask
    return cv2.bitwise_and(mask, cv2.bitwise_not(cv2.dilate(made, np.ones((side, side), np.uint8))))


def _plants(mask: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """Labels of the plants in a mask: regions within the grow margin of each
    other are one plant."""
    grow = max(1, int(round(config.grow_fraction * mask.shape[1])))
    joined = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
    return np.asarray(cv2.connectedComponents(joined, connectivity=8)[1])


def _drop_non_plants(mask: np.ndarray, image_bgr: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """Remove specks, and green regions whose shape and texture say they are
    objects: leaves are neither rectangles, rings nor smooth convex blobs.
    A box-like or smooth blob within the grow margin of a leafy region, and
    small beside it, is kept though: a leaf whose thin stalk the mask lost (a
    leaf seen zoomed in is as smooth as a lime, and an oblong one fills its
    rotated rectangle)."""
    _, found, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    labels = np.asarray(found, np.int32)
    areas = stats[:, cv2.CC_STAT_AREA]
    keep = areas >= config.min_area * mask.size
    keep[0] = False
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gradient = sobel_gradient(gray)
    inner = cv2.erode(mask, np.ones((3, 3), np.uint8)) > 0  # the outline's own gradient is not texture
    large = keep & (areas >= config.surface_area * mask.size)
    # the blurred gradient only where a region is large enough to be a sheet: most frames have none
    flat = sobel_gradient(cv2.GaussianBlur(gray, (0, 0), SURFACE_BLUR_PX)) if large.any() else None
    solid: list[int] = []
    for index in np.flatnonzero(keep & (areas >= config.shape_area * mask.size)):
        x, y, w, h = stats[index, :4]
        window = (slice(y, y + h), slice(x, x + w))
        region = labels[window] == index
        kind = _made_kind(region, gray[window], gradient[window], inner[window], config)
        if kind is None and flat is not None and large[index]:
            kind = "surface" if _is_surface(region & inner[window], gray[window], flat[window], config) else None
        keep[index] = kind is None
        if kind in ("box", "smooth"):
            solid.append(int(index))
    if solid:
        keep[_leaves_among(labels, keep, solid, config)] = True
    return keep[labels].astype(np.uint8) * 255


def sobel_gradient(gray: np.ndarray) -> np.ndarray:
    """The absolute Sobel gradient, x plus y."""
    return np.abs(cv2.Sobel(gray, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(gray, cv2.CV_32F, 0, 1))


def _leaves_among(labels: np.ndarray, leafy: np.ndarray, solid: list[int], config: ClassicalConfig) -> list[int]:
    """The solid regions (label numbers) that are leaves of a plant: within
    the grow margin of leafy regions, and at most ``min_core_share`` of their
    leafy area."""
    leafy_pixels = leafy[labels]
    plants = _plants((leafy_pixels | np.isin(labels, solid)).astype(np.uint8) * 255, config)
    leafy_area = np.bincount(plants[leafy_pixels], minlength=int(plants.max()) + 1)
    leaves = []
    for index in solid:
        pixels = labels == index
        plant = np.bincount(plants[pixels]).argmax()
        if np.count_nonzero(pixels) <= config.min_core_share * leafy_area[plant]:
            leaves.append(index)
    return leaves


def _made_kind(
    region: np.ndarray, gray: np.ndarray, gradient: np.ndarray, inner: np.ndarray, config: ClassicalConfig
) -> str | None:
    """What made object a region looks like, or None for leaves: "box" when it
    fills its rotated bounding rectangle (a tray, a mat, a card's patch),
    "ring" when it is hollow (a green pot's rim around the soil), "smooth"
    when it is convex and smooth (a lime, a ball, a plastic lid)."""
    points = cv2.findNonZero(region.astype(np.uint8))
    area = float(np.count_nonzero(region))
    (_, _), (rw, rh), _ = cv2.minAreaRect(points)
    if area >= config.max_rect_fill * rw * rh:
        return "box"
    outline, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if sum(cv2.contourArea(c) for c in outline) >= config.max_hollowness * area:
        return "ring"
    hull_area = cv2.contourArea(cv2.convexHull(points)) + 1.0
    inside = region & inner
    if area < config.max_solidity * hull_area or not inside.any():
        return None
    texture = float(gradient[inside].mean()) / (float(gray[inside].mean()) + 1.0)
    return "smooth" if texture < config.min_texture else None


def _is_surface(inside: np.ndarray, gray: np.ndarray, smooth_gradient: np.ndarray, config: ClassicalConfig) -> bool:
    """Whether a large region is a flat made surface (a green sheet or
    backdrop, cut by the pots and labels on it, whatever its outline): flat
    on most of its ``inside`` pixels. Leaves have veins, edges and shading
    nearly everywhere. The gradient is taken on a blurred copy, so a camera's
    noise does not pass for texture; a median, not a mean, so a plant lying
    on the sheet and joined to it does not make the sheet leafy."""
    if not inside.any():
        return False
    flatness = float(np.median(smooth_gradient[inside])) / (float(gray[inside].mean()) + 1.0)
    return flatness < config.surface_flatness


def nearest_plant(mask: np.ndarray, config: ClassicalConfig = ClassicalConfig()) -> np.ndarray | None:
    """The pixels of the plant nearest the frame's centre: regions within the
    grow margin of each other are one plant, and a plant's nearness is that of
    its ``body_share`` nearest pixels (of the frame; a quarter of a thin plant's),
    so the tip of a neighbour's leaf reaching the centre does not make the
    neighbour nearest. The leaves that point at it across a gap are its own
    (``_leaves_pointing_at``)."""
    plants = _plants(mask, config)
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return None
    height, width = mask.shape
    # Distances in half-frame units, so the shorter axis of a wide frame is not undercounted.
    distance = ((xs - width / 2) / (width / 2)) ** 2 + ((ys - height / 2) / (height / 2)) ** 2
    owner = plants[ys, xs]
    body = max(1, int(config.body_share * mask.size))
    nearness = {}
    for plant in np.unique(owner):
        mine = distance[owner == plant]
        k = min(body, max(1, mine.size // 4))  # a thin plant's body is a quarter of its pixels at most
        nearness[plant] = float(np.partition(mine, k - 1)[k - 1])
    nearest = min(nearness, key=lambda plant: nearness[plant])
    subject = (plants == nearest) & (mask > 0)
    return subject | _leaves_pointing_at(nearest, subject, mask, plants, config)


def _leaves_pointing_at(
    nearest: int, subject: np.ndarray, mask: np.ndarray, plants: np.ndarray, config: ClassicalConfig
) -> np.ndarray:
    """The oblong regions apart from the subject, and smaller than it, that
    point at it across a gap: its leaves whose stalks the mask lost (zoomed
    in, a rosette's leaves sit on long pale stalks), or a blade cut by a stake.
    A whole small plant points at its neighbour as well, which is why only the
    subject gathers leaves, and only smaller ones."""
    apart = ((mask > 0) & ~subject).astype(np.uint8)
    _, found, stats, _ = cv2.connectedComponentsWithStats(apart, connectivity=8)
    labels = np.asarray(found)
    size = np.count_nonzero(subject)
    leaves = np.zeros_like(subject)
    for index in np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= config.min_area * mask.size)[1:]:
        region = labels == index
        if stats[index, cv2.CC_STAT_AREA] <= size and _points_at(region, nearest, plants, config):
            leaves |= region
    return leaves


def _points_at(region: np.ndarray, target: int, plants: np.ndarray, config: ClassicalConfig) -> bool:
    """Whether an oblong region, carried on from one of its ends the way that
    end points, meets plant ``target`` before any other plant."""
    ys, xs = np.nonzero(region)
    points = np.column_stack([xs, ys]).astype(np.float32)
    (_, _), (rw, rh), _ = cv2.minAreaRect(points)
    length = max(rw, rh)
    if length < config.leaf_elongation * max(min(rw, rh), 1.0):
        return False
    reach = min(config.leaf_reach * length, config.max_leaf_reach * region.shape[1])
    own = int(plants[ys[0], xs[0]])
    return any(_first_plant_met(plants, tip, direction, reach, own) == target for tip, direction in _ends(points))


def _ends(points: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """A region's two ends along its long axis: where each lies (the mean of its
    last 15 %), and the unit direction it points (from the mean of the 25 % behind that)."""
    centre = points.mean(axis=0)
    axis = np.linalg.svd(points - centre, full_matrices=False)[2][0]
    ends = []
    for position in ((points - centre) @ axis, (centre - points) @ axis):
        tip_part = position >= np.quantile(position, 0.85)
        behind = (position >= np.quantile(position, 0.6)) & ~tip_part
        if not behind.any():
            continue
        tip = points[tip_part].mean(axis=0)
        direction = tip - points[behind].mean(axis=0)
        norm = float(np.hypot(*direction))
        if norm > 1e-6:
            ends.append((tip, direction / norm))
    return ends


def _first_plant_met(plants: np.ndarray, start: np.ndarray, direction: np.ndarray, reach: float, own: int) -> int:
    """The first plant other than ``own`` on the ray from ``start``, within ``reach`` pixels; 0 for none."""
    ray = start + np.outer(np.arange(1.0, reach), direction)
    x, y = ray[:, 0].round().astype(int), ray[:, 1].round().astype(int)
    height, width = plants.shape
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    met = plants[y[inside], x[inside]]
    met = met[(met != 0) & (met != own)]
    return int(met[0]) if met.size else 0


def normalise_exposure(image_bgr: np.ndarray, balance: bool = True) -> np.ndarray:
    """Grey-world white balance (unless ``balance`` is false), then a gain that
    puts the 98th percentile of brightness at 230: colour thresholds then mean
    the same under dim, bright or tinted light. The balance is held to ±25 %
    per channel, so a frame filled by a green plant is not turned grey."""
    pixels = image_bgr.astype(np.float32)
    means = pixels.reshape(-1, 3).mean(axis=0) + 1e-3
    if balance:
        pixels *= np.clip(means.mean() / means, 0.8, 1.25)
    brightest = pixels.max(axis=2).ravel()
    rank = int(0.98 * (brightest.size - 1))
    bright = float(np.partition(brightest, rank)[rank]) + 1e-3  # the 98th percentile, without a full sort
    return np.clip(pixels * (230.0 / bright), 0, 255).astype(np.uint8)


def working_copies(frame_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frame as the policy analyses it: downscaled to ``WORK_WIDTH`` and
    exposure-normalised, with the white balance and without it."""
    downscaled = _downscale(frame_bgr)
    return normalise_exposure(downscaled), normalise_exposure(downscaled, balance=False)


def _downscale(frame_bgr: np.ndarray) -> np.ndarray:
    height, width = frame_bgr.shape[:2]
    if width <= WORK_WIDTH:
        return frame_bgr
    return cv2.resize(frame_bgr, (WORK_WIDTH, round(height * WORK_WIDTH / width)), interpolation=cv2.INTER_AREA)
