"""Growth series from the captures folder, for ``notebooks/growth_series.ipynb``:
each plant's images by night, and its projected area measured by
vegetation-index segmentation.

Segmentation, after an exposure normalisation (a white balance on the near-grey
pixels, or the grey world where there are too few, and a gain
that puts the 98th percentile of brightness at 230, both measured on the lit
pixels only, so that the black padding of a cropped photo does not blow the
plant out; dim nights and tinted lamps then segment alike): pixels
whose excess-green index (2g − r − b on chromatic coordinates) is above
Otsu's threshold, and never below ``min_exg`` = 0.1 (pale leaves sit just
above it), that also have a green hue and some saturation (grey surfaces have
a little excess green, teal and cyan ones a lot); opened to drop specks. The plant is then the
component that is largest for its closeness to the image centre (the rig
centred it), with the components near it (leaves that appear apart). A
ring around the centre (the rim of a green pot, a tray's edge) is not a plant
and is left out; a green rim that the leaves have grown onto is cut away at the
convex hull of the soil it encloses (leaves lying over the rim go with it, so
image plants in pots that are not green when the area must be exact). Area is given in pixels of the image and in
pixels at zoom level 0 (``area_px0``): a level-n image shows (1 − n/20) of the
width and height of the level-0 view. Saved at the camera's own pixels (the
default: the crop itself), a pixel of it is a level-0 pixel; saved scaled back
to the sensor's size (or through an optical zoom), it covers (1 − n/20)² of
one. The sidecar's ``sensor_size`` says which. Nights imaged at different zoom
levels can then be compared.
"""

from __future__ import annotations

import datetime as dt
import html
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.zoom import window_fraction
from scheduler.captures import read_manifest
from selfcam_jax.classical import ClassicalConfig, vegetation_mask

MIN_EXG = 0.10
GREY_SATURATION = 70  # HSV saturation (of 255) below which a pixel is near grey
GREY_SHARE = 0.02  # balance on near-grey pixels when at least this share of the frame is
LIT = 20  # pixels whose brightest channel is below this are padding or shadow, not scene
CENTRE_SIGMA = 0.35  # in half-widths: the plant is near the centre of a centred image
JOIN_MARGIN = 0.03  # share of the width: leaves this close to the plant are part of it
RIM_HOLE_SHARE = 0.1  # holes in the plant's mask smaller than this share of it are gaps between leaves
SPECK_HOLE_SHARE = 0.005  # a hole this small (share of the plant's mask) is noise, in a rim or a leaf, not soil
JOIN_MIN_SHARE = 0.005  # smaller regions (share of the plant's largest) are specks, not leaves that appear apart
NEIGHBOUR_SHARE = 0.1  # a green region this share of the plant's area or more may be a plant


@dataclass(frozen=True)
class Capture:
    plant_id: str
    night: dt.date
    time: dt.datetime
    zoom: int
    image: Path
    sensor_width: int | None = None  # the camera's frame width at zoom 0; None: the image is that wide


@dataclass(frozen=True)
class Area:
    plant_id: str
    night: dt.date
    zoom: int
    area_px: int
    area_px0: float  # the same area in pixels at zoom level 0


def load_series(captures: str | Path) -> list[Capture]:
    """Every plant's images from the manifest, one per night (a night imaged
    twice keeps its last image), ordered by plant and night."""
    captures = Path(captures)
    latest: dict[tuple[str, str], Capture] = {}
    for row in read_manifest(captures / "manifest.csv"):
        if not row.get("image") or row.get("status") == "failed":
            continue
        latest[(row["plant_id"], row["night"])] = Capture(
            row["plant_id"],
            dt.date.fromisoformat(row["night"]),
            dt.datetime.fromisoformat(row["time"]),
            int(row["zoom"]) if row.get("zoom") else 0,
            captures / row["image"],
            _sensor_width(captures / row["sidecar"]) if row.get("sidecar") else None,
        )
    return sorted(latest.values(), key=lambda c: (c.plant_id, c.night))


def _sensor_width(sidecar: Path) -> int | None:
    """From the sidecar; captures made before it was recorded were saved at the sensor's size."""
    try:
        size = json.loads(sidecar.read_text()).get("sensor_size")
    except (OSError, ValueError):
        return None
    return int(size[0]) if size else None


@dataclass(frozen=True)
class Segmentation:
    """The plant a centred image holds, and what else green is in view."""

    plant: np.ndarray  # uint8 0/255 mask of the plant
    neighbours: int  # plant-sized green regions in view that are not part of it
    merged_far: bool  # a large region far from the plant's core was joined to it: maybe a neighbour's leaves


def plant_mask(image_bgr: np.ndarray, min_exg: float = MIN_EXG) -> np.ndarray:
    """uint8 0/255 mask of the plant in a centred image."""
    return segment(image_bgr, min_exg).plant


def segment(image_bgr: np.ndarray, min_exg: float = MIN_EXG) -> Segmentation:
    image = normalise(image_bgr)
    return _the_plant(vegetation_mask(image, ClassicalConfig(min_exg=min_exg)))


def normalise(image_bgr: np.ndarray) -> np.ndarray:
    """White balance (held to ±25 % a channel, so a frame full of leaves stays
    green) and a gain to put the lit pixels' 98th percentile at 230; measured
    on every fourth pixel each way (plenty for a mean and a percentile) and
    applied as one look-up table a channel."""
    sample = image_bgr[::4, ::4]
    pixels = sample.astype(np.float32)
    lit = pixels.max(axis=2) >= LIT
    if np.count_nonzero(lit) < 0.01 * lit.size:
        return image_bgr
    means = pixels[_white_reference(sample, lit)].mean(axis=0) + 1e-3
    balance = np.clip(means.mean() / means, 0.8, 1.25)
    bright = np.percentile((pixels[lit] * balance).max(axis=1), 98) + 1e-3
    levels = np.arange(256, dtype=np.float32)
    tables = [np.clip(levels * gain * (230.0 / bright), 0, 255).astype(np.uint8) for gain in balance]
    return cv2.merge([cv2.LUT(channel, table) for channel, table in zip(cv2.split(image_bgr), tables)])


def _white_reference(image_bgr: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """The pixels to balance on: the near-grey ones (soil, pot rims, labels)
    where there are enough of them, since a coloured bench or tray that fills
    the frame would tint a grey-world balance; else all lit pixels (under a
    tinted lamp nothing is near grey, and the grey world is right)."""
    grey = lit & (cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)[..., 1] < GREY_SATURATION)
    return grey if np.count_nonzero(grey) >= GREY_SHARE * lit.size else lit


def _the_plant(mask: np.ndarray) -> Segmentation:
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    empty = Segmentation(np.zeros_like(mask), 0, False)
    if count <= 1:
        return empty
    height, width = mask.shape
    offsets = (centroids[1:] - [width / 2, height / 2]) / [width / 2, height / 2]
    areas = stats[1:, cv2.CC_STAT_AREA]
    score = areas * np.exp(-(offsets**2).sum(axis=1) / (2 * CENTRE_SIGMA**2))
    rings = _rings(labels, stats)
    if rings.all():
        return empty
    score[rings] = -1
    core = int(np.argmax(score))
    boxes = stats[1:, :4].astype(float)
    # Specks (noise, a textured bench's green flecks) never join: chained box to box, they would reach the edges.
    eligible = ~rings & (areas >= JOIN_MIN_SHARE * areas[core])
    chosen = _joined(boxes, core, eligible, JOIN_MARGIN * width)
    plant = _inside_its_rim(np.isin(labels, np.flatnonzero(chosen) + 1).astype(np.uint8) * 255)
    plant_sized = areas >= NEIGHBOUR_SHARE * areas[chosen].sum()
    return Segmentation(
        plant,
        neighbours=int(np.count_nonzero(plant_sized & ~chosen & ~rings)),
        merged_far=_far_from(boxes, core, chosen & plant_sized),
    )


def _joined(boxes: np.ndarray, core: int, eligible: np.ndarray, margin: float) -> np.ndarray:
    """The core component and every eligible one whose box comes within the
    margin of the boxes joined so far (leaves that appear apart)."""
    chosen = np.zeros(len(boxes), bool)
    chosen[core] = True
    while True:
        x0, y0 = boxes[chosen, 0].min() - margin, boxes[chosen, 1].min() - margin
        x1 = (boxes[chosen, 0] + boxes[chosen, 2]).max() + margin
        y1 = (boxes[chosen, 1] + boxes[chosen, 3]).max() + margin
        near = (
            ~chosen
            & eligible
            & (boxes[:, 0] <= x1)
            & (boxes[:, 0] + boxes[:, 2] >= x0)
            & (boxes[:, 1] <= y1)
            & (boxes[:, 1] + boxes[:, 3] >= y0)
        )
        if not near.any():
            return chosen
        chosen |= near


def _far_from(boxes: np.ndarray, core: int, joined: np.ndarray) -> bool:
    """Whether a large joined component lies wholly outside the core's box: a
    leaf of the plant overlaps its own rosette's box, a neighbour does not."""
    x0, y0, w, h = boxes[core]
    others = joined.copy()
    others[core] = False
    outside = (boxes[:, 0] > x0 + w) | (boxes[:, 0] + boxes[:, 2] < x0) | (boxes[:, 1] > y0 + h)
    outside |= boxes[:, 1] + boxes[:, 3] < y0
    return bool((others & outside).any())


def _inside_its_rim(plant: np.ndarray) -> np.ndarray:
    """The plant without the green pot rim its leaves have grown onto. The
    soil the rim encloses shows as holes in the mask (cut into pieces where
    leaves reach the rim); when what lies outside those holes' convex hull
    closes round it, that is the rim, and only what lies inside is plant. A
    rosette's leaf tips beyond the gaps between its leaves close round nothing."""
    holes = _soil_holes(plant)
    if np.count_nonzero(holes) < RIM_HOLE_SHARE * np.count_nonzero(plant):
        return plant
    inside = np.zeros_like(plant)
    cv2.fillPoly(inside, [cv2.convexHull(cv2.findNonZero(holes.astype(np.uint8)))], 255)
    rim = cv2.bitwise_and(plant, cv2.bitwise_not(inside))
    enclosed = np.count_nonzero(_holes(rim) & (inside > 0))
    if enclosed < 0.9 * np.count_nonzero(inside):
        return plant
    return cv2.bitwise_and(plant, inside)


def _soil_holes(plant: np.ndarray) -> np.ndarray:
    """The plant mask's holes less its specks: the sensor's noise leaves
    pixel-sized holes inside a green rim too, and the convex hull round them
    would reach into the rim and keep half of it as leaf."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(_holes(plant).astype(np.uint8), connectivity=4)
    large = stats[:, cv2.CC_STAT_AREA] >= SPECK_HOLE_SHARE * np.count_nonzero(plant)
    large[0] = False  # label 0 is everything that is not a hole
    return large[labels]


def _holes(mask: np.ndarray) -> np.ndarray:
    """Boolean: the pixels not in the mask that the border cannot reach without crossing it."""
    padded = cv2.copyMakeBorder((mask > 0).astype(np.uint8) * 255, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    cv2.floodFill(padded, None, (0, 0), 255)
    return padded[1:-1, 1:-1] == 0


def _rings(labels: np.ndarray, stats: np.ndarray) -> np.ndarray:
    """Which components ring the image centre; only one whose box holds the
    centre can."""
    height, width = labels.shape
    x0, y0, w, h = (stats[1:, i] for i in range(4))
    holds = (x0 <= width // 2) & (x0 + w > width // 2) & (y0 <= height // 2) & (y0 + h > height // 2)
    rings = np.zeros(len(stats) - 1, bool)
    for index in np.flatnonzero(holds):
        rings[index] = _rings_the_centre(labels == index + 1)
    return rings


def _rings_the_centre(component: np.ndarray) -> bool:
    """Whether a component is a ring around the image centre: the centre is
    not in it but in a hole of it that is larger than the ring itself."""
    height, width = component.shape
    centre = (height // 2, width // 2)
    if component[centre]:
        return False
    holes = _holes(component)
    return bool(holes[centre]) and np.count_nonzero(holes) > np.count_nonzero(component)


def projected_area(image_bgr: np.ndarray, zoom: int = 0, sensor_width: int | None = None) -> tuple[int, float]:
    """(pixels of plant, the same in pixels at zoom level 0). ``sensor_width``:
    the camera's width at zoom 0 (None: the image is that wide, as a scaled or
    optically zoomed view is)."""
    pixels = int(np.count_nonzero(plant_mask(image_bgr)))
    level0_pixels_per_pixel = window_fraction(zoom) * (sensor_width or image_bgr.shape[1]) / image_bgr.shape[1]
    return pixels, pixels * level0_pixels_per_pixel**2


def measure(series: list[Capture]) -> list[Area]:
    areas = []
    for capture in series:
        image = cv2.imread(str(capture.image))
        if image is None:
            raise ValueError(f"{capture.image}: cannot be read as an image")
        pixels, at_zoom0 = projected_area(image, capture.zoom, capture.sensor_width)
        areas.append(Area(capture.plant_id, capture.night, capture.zoom, pixels, at_zoom0))
    return areas


def rank_correlation(values: list[float]) -> float | None:
    """Spearman's rank correlation of the values with their order (1: always
    rising); None for fewer than two values."""
    n = len(values)
    if n < 2:
        return None
    ranks = np.argsort(np.argsort(values))
    return float(1 - 6 * np.sum((ranks - np.arange(n)) ** 2) / (n * (n**2 - 1)))


def growth_summary(areas: list[Area]) -> dict[str, dict]:
    """Per plant: its nights, areas at zoom 0, the rank correlation of area
    with time, and the last area over the first (None when the first is 0)."""
    summary: dict[str, dict] = {}
    for plant in sorted({a.plant_id for a in areas}):
        own = sorted((a for a in areas if a.plant_id == plant), key=lambda a: a.night)
        values = [a.area_px0 for a in own]
        summary[plant] = {
            "nights": [a.night.isoformat() for a in own],
            "area_px0": values,
            "zoom": [a.zoom for a in own],
            "rank_correlation": rank_correlation(values),
            "growth": values[-1] / values[0] if values[0] > 0 else None,
        }
    return summary


def contact_grid(series: list[Capture], thumb: int = 160, masks: bool = False):
    """A matplotlib figure: one row per plant, one column per night; with
    ``masks`` the plant's segmented outline is drawn on each image."""
    import matplotlib.pyplot as plt

    plants = sorted({c.plant_id for c in series})
    nights = sorted({c.night for c in series})
    figure, axes = plt.subplots(
        len(plants), len(nights), squeeze=False, figsize=(1.3 * len(nights) + 0.5, 1.1 * len(plants) + 0.5)
    )
    by_key = {(c.plant_id, c.night): c for c in series}
    for row, plant in enumerate(plants):
        for column, night in enumerate(nights):
            axis = axes[row][column]
            axis.set_xticks([])
            axis.set_yticks([])
            if column == 0:
                axis.set_ylabel(plant, rotation=0, ha="right", va="center")
            if row == 0:
                axis.set_title(night.strftime("%m-%d"), fontsize=8)
            capture = by_key.get((plant, night))
            if capture is not None:
                axis.imshow(_thumbnail(capture.image, thumb, masks))
    figure.tight_layout()
    return figure


def _thumbnail(path: Path, width: int, with_mask: bool) -> np.ndarray:
    image = cv2.imread(str(path))
    if with_mask:
        contours, _ = cv2.findContours(plant_mask(image), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, (255, 0, 255), max(1, image.shape[1] // 160))
    height = max(1, round(image.shape[0] * width / image.shape[1]))
    return cv2.cvtColor(cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)


def plot_growth(areas: list[Area]):
    """Projected area at zoom 0 against the night, one line per plant."""
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for plant, data in growth_summary(areas).items():
        axis.plot([dt.date.fromisoformat(n) for n in data["nights"]], data["area_px0"], marker="o", label=plant)
    axis.set_xlabel("night")
    axis.set_ylabel("projected area (pixels at zoom 0)")
    axis.legend(title="plant")
    figure.autofmt_xdate()
    figure.tight_layout()
    return figure


def summary_html(summary: dict[str, dict]) -> str:
    """``growth_summary`` as an HTML table, for the notebook."""

    def cell(value: float | None, digits: int = 2) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    rows = "".join(
        f"<tr><td>{html.escape(plant)}</td><td>{len(s['nights'])}</td><td>{cell(s['area_px0'][0], 0)}</td>"
        f"<td>{cell(s['area_px0'][-1], 0)}</td><td>{cell(s['growth'])}</td>"
        f"<td>{cell(s['rank_correlation'])}</td></tr>"
        for plant, s in summary.items()
    )
    return (
        "<table><tr><th>plant</th><th>nights</th><th>first area (px at zoom 0)</th><th>last area</th>"
        "<th>last / first</th><th>rank correlation with time</th></tr>" + rows + "</table>"
    )
