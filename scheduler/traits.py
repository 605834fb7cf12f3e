"""Per-plant traits from the captures folder: one row per image, with the
plant's projected area in pixels, in level-0 pixels and in mm² on the bench,
its size, where it sits in the frame, and a ``quality`` flag that says why a
number should not be trusted.

The plant is the one the policy centred (``scheduler.growth.segment``): the
green region largest for its closeness to the image centre, with the leaves
near it; other plant-sized green regions are neighbours, counted and never
measured. Millimetres come from the geometry of a pan-tilt head looking at a
plane: each plant pixel's ray, from the calibration's camera matrix at the
image's zoom level and the sidecar's pan and tilt, meets the plane the leaves
lie in, ``camera_height_m`` below the camera (the site's ``[geometry]``), and
the pixel covers H² / (fx·fy·|r_z|³) of it there (r = R·K⁻¹·(u, v, 1), R the
camera's rotation; the area element of a central projection onto a plane).
Leaves that stand up out of that plane (a side view) are not measured right.

On the simulated rig each row also carries ``truth_area_mm2``, the plant's
true leaf area that night, from the sidecar's truth.

    selfcam traits --captures captures --out traits.csv
    pandas.read_csv("traits.csv", parse_dates=["night"])
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.calibration import geometry
from rig.calibration.model import Calibration
from rig.files import atomic_write_text
from rig.zoom import window_fraction
from scheduler.captures import read_manifest
from scheduler.growth import LIT, Segmentation, segment
from scheduler.rigs import site_calibration
from scheduler.site import Site
from validation.problems import bad_input

COLUMNS = (
    "night",
    "plant_id",
    "image",
    "zoom",
    "area_px",
    "area_px0",
    "area_mm2",
    "width_mm",
    "height_mm",
    "centroid_dx",
    "centroid_dy",
    "touches_edge",
    "neighbours_in_frame",
    "quality",
    "truth_area_mm2",
)
DARK_P98 = 30  # an image whose lit pixels' 98th percentile of brightness is below this is under-exposed
BLOWN_SHARE = 0.2  # a plant with more than this share of its pixels at 250 or more is over-exposed
OFF_CENTRE = 0.25  # a plant whose centroid is further than this (in half-widths) from the centre was not centred


@dataclass(frozen=True)
class BenchGeometry:
    """How a pixel of a saved image maps to the plane the leaves lie in."""

    calibration: Calibration
    camera_height_m: float

    def image_matrix(self, sensor_size: tuple[int, int], image_size: tuple[int, int], zoom: int) -> np.ndarray:
        """K of a saved image: the camera's at that zoom level, scaled to the
        image (a native crop is smaller than the sensor, an upsampled or
        optical view is as wide)."""
        K = self.calibration.camera_matrix(*sensor_size, zoom)
        scale = image_size[0] / sensor_size[0]
        return np.diag([scale, scale, 1.0]) @ K

    def pixel_areas_mm2(
        self, K: np.ndarray, pan: float, tilt: float, us: np.ndarray, vs: np.ndarray
    ) -> np.ndarray | None:
        """The plane area each pixel (us, vs) covers, in mm²; None when a pixel's
        ray does not meet the plane (it looks above the horizon)."""
        # only the rays' world z is needed: one row of the rotation, not the whole product (a hot path)
        normalised = self._normalised(K, us, vs)
        down = geometry.camera_to_world(pan, tilt)[2]
        r_z = down[0] * normalised[:, 0] + down[1] * normalised[:, 1] + down[2]
        if np.any(r_z >= 0):
            return None
        height_mm = self.camera_height_m * 1000.0
        return height_mm**2 / (K[0, 0] * K[1, 1] * np.abs(r_z) ** 3)

    def plane_points_mm(self, K: np.ndarray, pan: float, tilt: float, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
        """Where each pixel's ray meets the plane, in mm, on axes turned with the
        pan: across the line of sight and along it (N×2)."""
        rays = self._world_rays(K, pan, tilt, us, vs)
        points = rays[:, :2] * (self.camera_height_m * 1000.0 / -rays[:, 2:3])
        p = math.radians(pan)
        across = np.array([math.cos(p), -math.sin(p)])
        along = np.array([math.sin(p), math.cos(p)])
        return np.stack([points @ across, points @ along], axis=1)

    def _world_rays(self, K: np.ndarray, pan: float, tilt: float, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
        """Each pixel's unnormalised ray R·K⁻¹·(u, v, 1) in world axes (N×3)."""
        normalised = self._normalised(K, us, vs)
        rays = np.column_stack([normalised, np.ones(len(normalised))])
        return rays @ geometry.camera_to_world(pan, tilt).T

    def _normalised(self, K: np.ndarray, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
        """K⁻¹·(u, v, 1) without its 1, lens distortion removed (to first order
        in the area: the distortion's own stretch of a pixel is left out)."""
        points = np.column_stack([us, vs]).astype(np.float64)
        dist = np.asarray(self.calibration.dist, dtype=np.float64).ravel()
        if not np.any(dist):
            return np.column_stack([(points[:, 0] - K[0, 2]) / K[0, 0], (points[:, 1] - K[1, 2]) / K[1, 1]])
        return cv2.undistortPoints(points.reshape(-1, 1, 2), K, dist).reshape(-1, 2)


def site_geometry(site: Site) -> BenchGeometry:
    """The site's calibration (``scheduler.rigs.site_calibration``) and camera
    height; bad input if either is missing."""
    height = site.camera_height_m
    if height is None:
        raise bad_input(
            site.path,
            "traits in mm² need the camera's height above the plane the plants' leaves lie in: "
            "measure it and set camera_height_m = <metres> under [geometry]",
            item="geometry",
            key="camera_height_m",
        )
    return BenchGeometry(site_calibration(site), height)


@dataclass(frozen=True)
class Sidecar:
    """What traits need of a capture's sidecar, and what it lacks."""

    pan: float | None
    tilt: float | None
    zoom: int | None
    sensor_size: tuple[int, int] | None
    converged: bool
    fallback: str
    truth_area_mm2: float | None
    calibration_id: str
    missing: tuple[str, ...]

    @classmethod
    def absent(cls) -> Sidecar:
        return cls(None, None, None, None, False, "", None, "", ("sidecar",))

    @classmethod
    def read(cls, path: Path) -> Sidecar:
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            return cls.absent()
        except (OSError, ValueError) as error:
            raise bad_input(path, f"is not a readable JSON sidecar ({error})") from None
        missing = tuple(key for key in ("pan", "tilt", "zoom") if data.get(key) is None)
        size = data.get("sensor_size")
        truth = data.get("truth") or {}
        return cls(
            _number(data.get("pan")),
            _number(data.get("tilt")),
            int(data["zoom"]) if data.get("zoom") is not None else None,
            (int(size[0]), int(size[1])) if size else None,
            bool(data.get("converged")),
            str(data.get("fallback") or ""),
            _number(truth.get("leaf_area_mm2")),
            str(data.get("calibration_id") or ""),
            missing,
        )


def _number(value: object) -> float | None:
    return float(value) if isinstance(value, (int, float)) else None


def imaged_rows(captures: Path) -> list[dict]:
    """The manifest rows that hold an image, in its order (a night imaged twice
    gives both; the later one is the night's image)."""
    manifest = captures / "manifest.csv"
    if not manifest.is_file():
        raise bad_input(captures, "has no manifest.csv: is this a captures folder (the site's output)?")
    return [row for row in read_manifest(manifest) if row.get("image") and row.get("status") != "failed"]


def measure_captures(captures: Path, geometry: BenchGeometry | None) -> list[dict]:
    """One traits row per image in the captures folder."""
    return [measure_capture(captures, row, geometry) for row in imaged_rows(captures)]


def measure_capture(captures: Path, row: dict, geometry: BenchGeometry | None) -> dict:
    """The traits of one manifest row's image."""
    sidecar = Sidecar.read(captures / row["sidecar"]) if row.get("sidecar") else Sidecar.absent()
    traits: dict = {column: None for column in COLUMNS}
    traits.update(night=row["night"], plant_id=row["plant_id"], image=row["image"], zoom=sidecar.zoom)
    traits["truth_area_mm2"] = _rounded(sidecar.truth_area_mm2, 1)
    image = cv2.imread(str(captures / row["image"]))
    if image is None:
        traits["quality"] = "image missing or unreadable"
        return traits
    seen = segment(image)
    ys, xs = np.nonzero(seen.plant)
    traits.update(_in_pixels(seen, xs, ys, sidecar))
    if geometry is not None and len(xs):
        traits.update(_in_millimetres(seen.plant, xs, ys, sidecar, geometry))
    traits["quality"] = "; ".join(_doubts(image, seen, sidecar, traits, geometry))
    return traits


def _in_pixels(seen: Segmentation, xs: np.ndarray, ys: np.ndarray, sidecar: Sidecar) -> dict:
    """Area, level-0 area, centroid and edge contact of the plant pixels (xs, ys)."""
    height, width = seen.plant.shape
    area = len(xs)
    level0 = None
    if sidecar.zoom is not None and area:
        sensor_width = sidecar.sensor_size[0] if sidecar.sensor_size else width
        level0 = area * (window_fraction(sidecar.zoom) * sensor_width / width) ** 2
    edge = area > 0 and (xs.min() == 0 or ys.min() == 0 or xs.max() == width - 1 or ys.max() == height - 1)
    return {
        "area_px": area,
        "area_px0": _rounded(level0, 1),
        "centroid_dx": _rounded((xs.mean() - width / 2) / (width / 2), 4) if area else None,
        "centroid_dy": _rounded(-(ys.mean() - height / 2) / (height / 2), 4) if area else None,
        "touches_edge": bool(edge),
        "neighbours_in_frame": seen.neighbours,
    }


def _in_millimetres(
    plant: np.ndarray, xs: np.ndarray, ys: np.ndarray, sidecar: Sidecar, geometry: BenchGeometry
) -> dict:
    """Area in mm² and extent on the plane of the plant pixels (xs, ys); nothing without the sidecar's pose."""
    if sidecar.missing:
        return {}
    assert sidecar.pan is not None and sidecar.tilt is not None and sidecar.zoom is not None
    image_size = (plant.shape[1], plant.shape[0])
    K = geometry.image_matrix(sidecar.sensor_size or image_size, image_size, sidecar.zoom)
    areas = geometry.pixel_areas_mm2(K, sidecar.pan, sidecar.tilt, xs, ys)
    if areas is None:
        return {}
    outline = _outline_pixels(plant)
    points = geometry.plane_points_mm(K, sidecar.pan, sidecar.tilt, outline[:, 0], outline[:, 1])
    extent = points.max(axis=0) - points.min(axis=0)
    return {
        "area_mm2": _rounded(float(areas.sum()), 1),
        "width_mm": _rounded(extent[0], 1),
        "height_mm": _rounded(extent[1], 1),
    }


def _outline_pixels(mask: np.ndarray) -> np.ndarray:
    """(N×2) x, y of the plant's outer contour points: its extent, cheaply."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)


def _doubts(
    image: np.ndarray, seen: Segmentation, sidecar: Sidecar, traits: dict, geometry: BenchGeometry | None
) -> list[str]:
    """Each reason the row's numbers should not be trusted, worst first."""
    doubts = []
    if not traits["area_px"]:
        doubts.append("no plant found")
    if "sidecar" in sidecar.missing:
        doubts.append("no sidecar")
    elif sidecar.missing:
        doubts.append(f"sidecar lacks {', '.join(sidecar.missing)}")
    if traits["touches_edge"]:
        doubts.append("plant cut by the frame")
    if "best" in sidecar.fallback:  # "best_frame", or "classical+best frame" after a model's fallback
        doubts.append("not converged: best-frame fallback")
    elif not sidecar.converged:
        doubts.append(f"not converged{': ' + sidecar.fallback.replace('_', ' ') if sidecar.fallback else ''}")
    if seen.merged_far:
        doubts.append("neighbour merged")
    if traits["area_px"] and math.hypot(traits["centroid_dx"], traits["centroid_dy"]) > OFF_CENTRE:
        doubts.append("plant off centre")
    doubts += _exposure_doubts(image, seen.plant)
    if geometry is None:
        doubts.append("no geometry: area in pixels only")
    elif geometry.calibration.source and sidecar.calibration_id not in ("", geometry.calibration.id):
        doubts.append(f"imaged with calibration {sidecar.calibration_id}, measured with {geometry.calibration.id}")
    elif traits["area_px"] and not sidecar.missing and traits["area_mm2"] is None:
        doubts.append("the view looks above the plane: no mm²")
    return doubts


def _exposure_doubts(image: np.ndarray, plant: np.ndarray) -> list[str]:
    b, g, r = cv2.split(image)
    brightest = cv2.max(cv2.max(b, g), r)
    sample = brightest[::4, ::4]
    lit = sample[sample >= LIT]
    if lit.size < 0.01 * sample.size or np.percentile(lit, 98) < DARK_P98:
        return ["under-exposed"]
    on_plant = brightest[plant > 0]
    if on_plant.size and np.count_nonzero(on_plant >= 250) > BLOWN_SHARE * on_plant.size:
        return ["over-exposed"]
    return []


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(float(value), digits)


def write_traits(rows: list[dict], out: Path, columns: tuple[str, ...] = COLUMNS) -> None:
    """The rows as CSV (empty cells for unknown numbers), written atomically."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: "" if row.get(key) is None else row[key] for key in columns})
    atomic_write_text(out, buffer.getvalue())


def area_errors(rows: list[dict]) -> list[float]:
    """|area − truth| / truth of each unflagged row that has both (simulated captures)."""
    return [
        abs(row["area_mm2"] - row["truth_area_mm2"]) / row["truth_area_mm2"]
        for row in rows
        if not row["quality"] and row["area_mm2"] is not None and row["truth_area_mm2"]
    ]


def nightly(rows: list[dict]) -> list[dict]:
    """Each plant's image of each night: the last one the manifest lists."""
    latest = {(row["plant_id"], row["night"]): row for row in rows}
    return sorted(latest.values(), key=lambda row: (row["plant_id"], row["night"]))


def plot_traits(rows: list[dict]):
    """Projected area in mm² (level-0 pixels where there is no geometry)
    against the night, one line per plant; flagged nights drawn hollow, and
    the simulator's true area dashed where the rows carry it."""
    import matplotlib.pyplot as plt

    rows = nightly(rows)
    in_mm2 = any(row["area_mm2"] is not None for row in rows)
    key = "area_mm2" if in_mm2 else "area_px0"
    figure, axis = plt.subplots(figsize=(8, 4.5))
    for plant in sorted({row["plant_id"] for row in rows}):
        own = [row for row in rows if row["plant_id"] == plant and row[key] is not None]
        nights = [np.datetime64(row["night"]) for row in own]
        (line,) = axis.plot(nights, [row[key] for row in own], label=plant)
        flagged = [(night, row[key]) for night, row in zip(nights, own) if row["quality"]]
        clean = [(night, row[key]) for night, row in zip(nights, own) if not row["quality"]]
        if clean:
            axis.plot(*zip(*clean), "o", color=line.get_color())
        if flagged:
            axis.plot(*zip(*flagged), "o", mfc="none", color=line.get_color())
        truth = [(night, row["truth_area_mm2"]) for night, row in zip(nights, own) if row["truth_area_mm2"]]
        if truth and in_mm2:
            axis.plot(*zip(*truth), "--", color=line.get_color(), linewidth=1)
    axis.set_xlabel("night")
    axis.set_ylabel("projected leaf area (mm²)" if in_mm2 else "projected area (pixels at zoom 0)")
    axis.set_title("filled: trusted; hollow: flagged (see quality)" + ("; dashed: true area" if in_mm2 else ""))
    axis.legend(title="plant", fontsize=8, ncols=2)
    figure.autofmt_xdate()
    figure.tight_layout()
    return figure
