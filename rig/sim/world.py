"""The simulated world: a bench of potted plants and clutter in front of a
wall, seen by a pinhole camera on a pan-tilt head (the thesis rig: 12 mm lens, 1920×1080).

Every surface is a textured plane, and each view is rendered with the exact
homography of the rotated pinhole camera for that plane (rig/calibration/geometry.py), so
panning behaves as a rotation (straight lines bend into perspective), not as a
shifted crop. The world knows the truth for any view: where each subject's
centre and extent project, the zoom level that frames it, and a saliency mask.
Everything is deterministic from the seed.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import cv2
import numpy as np

from rig import zoom
from rig.calibration import geometry
from rig.sim import textures
from rig.sim.photo_plants import PhotoPlant, PhotoPrint
from rig.sim.plants import Genome, Plant
from rig.sim.props import GREEN_KINDS, KINDS, EverydayObject, Prop

WORLD_KINDS = ("procedural", "photo")


class Thing(Protocol):
    def sprite(self, day: int) -> tuple[np.ndarray, tuple[float, float]]: ...


@dataclass(frozen=True)
class WorldConfig:
    rig_height_m: float = 0.7  # the camera's centre above the bench
    bench_x_m: tuple[float, float] = (-2.5, 2.5)
    bench_y_m: tuple[float, float] = (0.4, 4.0)  # from near the rig to the wall
    wall_height_m: float = 2.5
    bench_texel_m: float = 0.0012
    wall_texel_m: float = 0.004
    focal_px: float = 4800.0  # at the reference width (Flea3 + 12 mm lens)
    reference_width: int = 1920
    pot_nudge_m: float = 0.025  # how far a pot sits from where the roster says
    clutter: int = 40  # props scattered over the bench
    cluttered: bool = True
    fill: float = 0.8  # the framing rule: a framed subject fills this share of the frame
    # "procedural": drawn plants; "photo": real plant photographs among real photos
    # and green non-plants (see docs/real-plants.md).
    kind: str = "procedural"
    plant_sources: str = "train"  # the photo world's plants: "train", "test" (test-only sources) or "all"

    def __post_init__(self) -> None:
        if self.kind not in WORLD_KINDS:
            raise ValueError(f"world kind must be one of {', '.join(WORLD_KINDS)}, got {self.kind!r}")


@dataclass(frozen=True)
class View:
    pan: float
    tilt: float
    zoom: int = 0
    width: int = 1920
    height: int = 1080


@dataclass(frozen=True)
class Lighting:
    gain: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # B, G, R multipliers
    vignette: float = 0.2
    blur_sigma: float = 0.0
    noise_sigma: float = 2.0
    jpeg_quality: int = 0  # 0: frames are not JPEG-compressed

    @classmethod
    def random(cls, rng: np.random.Generator) -> Lighting:
        return cls(
            gain=float(rng.uniform(0.6, 1.3)),
            white_balance=tuple(float(v) for v in rng.uniform(0.8, 1.2, 3)),
            vignette=float(rng.uniform(0.0, 0.4)),
            blur_sigma=float(rng.choice([0, 0, 0.7, 1.2])),
            noise_sigma=float(rng.uniform(1.0, 5.0)),
        )

    @classmethod
    def random_photo(cls, rng: np.random.Generator) -> Lighting:
        """As ``random``, and the frames JPEG-compressed as a web camera's are."""
        return replace(cls.random(rng), jpeg_quality=int(rng.integers(60, 95)))


@dataclass
class Placed:
    """A thing lying on the bench at (x, y) metres, turned by ``angle`` radians;
    or, ``upright``, standing at (x, y) on ``base_m`` (a pot's height) and facing
    the rig, like a plant photographed from the side."""

    id: str
    thing: Thing
    x: float
    y: float
    angle: float = 0.0
    is_subject: bool = False
    layer: int = 1  # drawn in increasing layer order (upright things: farthest first)
    upright: bool = False
    base_m: float = 0.0
    _pyramids: dict = field(default_factory=dict, repr=False)

    @property
    def is_plant(self) -> bool:
        return isinstance(self.thing, (Plant, PhotoPlant))

    def sprite_levels(self, day: int) -> list[np.ndarray]:
        """The sprite and its pyramid of halvings, so minified sprites don't alias."""
        if day not in self._pyramids:
            image, _ = self.thing.sprite(day)
            levels = [image]
            while min(levels[-1].shape[:2]) > 16:
                levels.append(cv2.pyrDown(levels[-1]))
            self._pyramids = {day: levels}  # one day at a time is all a night needs
        return self._pyramids[day]

    def plane_frame(self, day: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World origin and per-pixel axes of the sprite's top-left corner on the bench."""
        image, (w_m, h_m) = self.thing.sprite(day)
        h_px, w_px = image.shape[:2]
        if self.upright:
            # Across the line of sight from the rig, and straight down from the top edge.
            across = np.array([self.y, -self.x, 0.0]) / max(math.hypot(self.x, self.y), 1e-9)
            axis_u, axis_v = across * (w_m / w_px), np.array([0.0, 0.0, -h_m / h_px])
            return np.array([self.x, self.y, self.base_m + h_m]) - axis_u * w_px / 2, axis_u, axis_v
        c, s = math.cos(self.angle), math.sin(self.angle)
        axis_u = np.array([c, s, 0.0]) * (w_m / w_px)
        axis_v = np.array([s, -c, 0.0]) * (h_m / h_px)
        origin = np.array([self.x, self.y, 0.0]) - axis_u * w_px / 2 - axis_v * h_px / 2
        return origin, axis_u, axis_v

    def draw_order(self) -> tuple[int, float]:
        """Painter's order: by layer, and upright things from the farthest in."""
        return self.layer, -math.hypot(self.x, self.y) if self.upright else 0.0


@dataclass(frozen=True)
class SubjectTruth:
    """Where a subject is in one view (docs/conventions.md, Offsets: dx > 0 right, dy > 0 up)."""

    id: str
    centre_px: tuple[float, float]
    bbox_px: tuple[float, float, float, float]  # x0, y0, x1, y1 (may extend past the frame)
    dx: float
    dy: float
    extent: tuple[float, float]  # width and height as fractions of the frame
    optimal_zoom: int  # the absolute zoom level that frames it (the framing rule)
    in_view: bool
    leaf_area_m2: float  # its true projected area on the plane it lies or stands on (``World.leaf_area_m2``)


class World:
    def __init__(self, config: WorldConfig, seed: int, things: list[Placed], lighting: Lighting):
        self.config = config
        self.seed = seed
        self.things = sorted(things, key=Placed.draw_order)
        self.lighting = lighting
        self.centre = np.array([0.0, 0.0, config.rig_height_m])
        rng = np.random.default_rng([seed, 1])
        self.bench = _bench_texture(rng, config)
        self.wall = (
            textures.photo_mosaic(rng, _wall_size(config)) if config.kind == "photo" else _wall_texture(rng, config)
        )
        self._by_id = {p.id: p for p in things}

    # -- building worlds ---------------------------------------------------------------

    @classmethod
    def for_roster(
        cls, plants: list[tuple[str, float, float]], seed: int, config: WorldConfig = WorldConfig()
    ) -> World:
        """A bench holding the roster's plants, each in a pot that sits a little
        away from where the stored (pan, tilt) points, among clutter."""
        rng = np.random.default_rng([seed, 2])
        aims = {plant_id: _aim_point(config, pan, tilt) for plant_id, pan, tilt in plants}
        placed: list[Placed] = []
        for plant_id, pan, tilt in plants:
            own = np.random.default_rng([seed, zlib.crc32(plant_id.encode())])
            if config.kind == "photo":
                placed += _photo_roster_plant(own, config, plant_id, pan, tilt, _behind_another(aims, plant_id))
                continue
            x, y = aims[plant_id]
            x, y = x + own.normal(0, config.pot_nudge_m), y + own.normal(0, config.pot_nudge_m)
            placed += _potted_plant(own, plant_id, x, y)
        placed += _clutter(rng, config, placed)
        return cls(config, seed, placed, _lighting(rng, config))

    @classmethod
    def random_scene(
        cls,
        seed: int,
        config: WorldConfig = WorldConfig(),
        subjects: int = 3,
        plant_share: float = 0.5,
        plants_only: bool = False,
    ) -> World:
        """A scene for training data: plants and everyday objects as subjects,
        scattered where the rig can see them. ``plants_only``: a lab bench
        instead, every subject a plant, each pot a roster's spacing from one
        already placed (neighbours in view), everyday objects among them as
        distractors, never subjects."""
        if plants_only:
            return cls._plant_bench(seed, config, subjects)
        rng = np.random.default_rng([seed, 3])
        placed: list[Placed] = []
        for index in range(subjects):
            x, y = _free_spot(rng, config, placed, spacing=0.25)
            if rng.random() < plant_share:
                placed += _scene_plant(rng, config, f"s{seed}-{index}", x, y)
            else:
                placed.append(_everyday_object(rng, f"s{seed}-{index}", x, y, is_subject=True))
        placed += _clutter(rng, config, placed)
        return cls(config, seed, placed, Lighting.random_photo(rng) if config.kind == "photo" else Lighting.random(rng))

    @classmethod
    def _plant_bench(cls, seed: int, config: WorldConfig, subjects: int) -> World:
        rng = np.random.default_rng([seed, 4])
        placed: list[Placed] = []
        for index in range(subjects):
            x, y = _neighbour_spot(rng, config, placed)
            placed += _scene_plant(rng, config, f"s{seed}-{index}", x, y)
        for index in range(int(rng.integers(0, 3))):
            x, y = _neighbour_spot(rng, config, placed)
            placed.append(_everyday_object(rng, f"distractor-{index}", x, y, is_subject=False))
        placed += _clutter(rng, config, placed)
        return cls(config, seed, placed, Lighting.random_photo(rng) if config.kind == "photo" else Lighting.random(rng))

    # -- geometry ------------------------------------------------------------------------

    def camera_matrix(self, view: View) -> np.ndarray:
        f = self.config.focal_px * view.width / self.config.reference_width * zoom.focal_scale(view.zoom)
        return np.array([[f, 0, view.width / 2], [0, f, view.height / 2], [0, 0, 1.0]])

    def subject(self, subject_id: str) -> Placed:
        try:
            return self._by_id[subject_id]
        except KeyError:
            raise KeyError(f"no subject {subject_id!r} in this world") from None

    def subjects(self) -> list[Placed]:
        return [p for p in self.things if p.is_subject]

    def subject_outline(self, subject_id: str, day: int) -> np.ndarray:
        """World coordinates (N×3) of the convex hull of a subject's visible
        (opaque) pixels: its projection bounds the subject in any view."""
        placed = self.subject(subject_id)
        origin, axis_u, axis_v = placed.plane_frame(day)
        hull = _alpha_hull(placed.sprite_levels(day)[0])
        return origin + hull[:, :1] * axis_u + hull[:, 1:] * axis_v

    def leaf_area_m2(self, subject_id: str, day: int) -> float:
        """A plant's true projected leaf area: its mask's pixels times the area
        one sprite pixel covers on the plane it lies (or stands) on."""
        placed = self.subject(subject_id)
        _, axis_u, axis_v = placed.plane_frame(day)
        pixels = np.count_nonzero(placed.sprite_levels(day)[0][..., 3] > 127)
        return float(pixels * np.linalg.norm(np.cross(axis_u, axis_v)))

    def truth(self, view: View, day: int, subject_id: str) -> SubjectTruth:
        """The subject's centre is the centre of its bounding box in the image:
        what a person framing it centres."""
        uv = geometry.project(
            self.camera_matrix(view), view.pan, view.tilt, self.centre, self.subject_outline(subject_id, day)
        )
        x0, y0 = np.min(uv, axis=0)
        x1, y1 = np.max(uv, axis=0)
        u, v = (x0 + x1) / 2, (y0 + y1) / 2
        extent = ((x1 - x0) / view.width, (y1 - y0) / view.height)
        return SubjectTruth(
            id=subject_id,
            centre_px=(float(u), float(v)),
            bbox_px=(float(x0), float(y0), float(x1), float(y1)),
            dx=float((u - view.width / 2) / (view.width / 2)),
            dy=float(-(v - view.height / 2) / (view.height / 2)),
            extent=(float(extent[0]), float(extent[1])),
            optimal_zoom=zoom.framing_level(extent[0], extent[1], view.zoom, self.config.fill),
            in_view=bool(0 <= u < view.width and 0 <= v < view.height),
            leaf_area_m2=self.leaf_area_m2(subject_id, day),
        )

    def centring_pose(self, subject_id: str, day: int, zoom_level: int = 0) -> tuple[float, float]:
        """The (pan, tilt) that puts a subject's centre at the image centre:
        aim at its outline's centroid, then correct by the remaining offset's
        ray until it is below a thousandth of a pixel."""
        pan, tilt = geometry.pan_tilt_of_direction(self.subject_outline(subject_id, day).mean(axis=0) - self.centre)
        view = View(pan, tilt, zoom_level)
        K = self.camera_matrix(view)
        for _ in range(8):
            truth = self.truth(view, day, subject_id)
            if max(abs(truth.dx) * view.width, abs(truth.dy) * view.height) < 2e-3:
                break
            ray = geometry.camera_to_world(view.pan, view.tilt) @ geometry.pixel_ray(K, *truth.centre_px)
            view = replace(view, **dict(zip(("pan", "tilt"), geometry.pan_tilt_of_direction(ray))))
        return view.pan, view.tilt

    # -- rendering -----------------------------------------------------------------------

    def render(self, view: View, day: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """One BGR uint8 frame. ``rng`` draws the sensor noise; None = noiseless."""
        K = self.camera_matrix(view)
        image = self._background(view, K)
        for placed in self.things:
            _paint(image, None, placed, view, K, self.centre, day)
        return _expose(image, self.lighting, rng)

    def saliency_mask(self, view: View, day: int, subject_ids: list[str] | None = None) -> np.ndarray:
        """uint8 mask (0/255) of the subjects' visible pixels; ``None`` = all subjects."""
        return self.visible_mask(view, day, lambda p: p.is_subject and (subject_ids is None or p.id in subject_ids))

    def plants_mask(self, view: View, day: int) -> np.ndarray:
        """uint8 mask (0/255) of every plant's visible pixels, subjects or not."""
        return self.visible_mask(view, day, lambda placed: placed.is_plant)

    def visible_mask(self, view: View, day: int, wanted: Callable[[Placed], bool]) -> np.ndarray:
        """uint8 mask (0/255) of the visible pixels of the things ``wanted``
        picks: the others are drawn too, so what they hide is not counted."""
        K = self.camera_matrix(view)
        coverage = np.zeros((view.height, view.width), np.float32)
        for placed in self.things:
            _paint(None, coverage, placed, view, K, self.centre, day, value=1.0 if wanted(placed) else 0.0)
        return (coverage > 0.5).astype(np.uint8) * 255

    def _background(self, view: View, K: np.ndarray) -> np.ndarray:
        cfg = self.config
        size = (view.width, view.height)
        x0, x1 = cfg.bench_x_m
        y0, y1 = cfg.bench_y_m
        bench_h = geometry.plane_homography(
            K,
            view.pan,
            view.tilt,
            self.centre,
            np.array([x0, y1, 0.0]),
            np.array([cfg.bench_texel_m, 0, 0]),
            np.array([0, -cfg.bench_texel_m, 0]),
        )
        wall_h = geometry.plane_homography(
            K,
            view.pan,
            view.tilt,
            self.centre,
            np.array([x0, y1, cfg.wall_height_m]),
            np.array([cfg.wall_texel_m, 0, 0]),
            np.array([0, 0, -cfg.wall_texel_m]),
        )
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        bench = cv2.warpPerspective(
            self.bench,
            np.linalg.inv(bench_h),
            size,
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(45, 50, 55),
        )
        wall = cv2.warpPerspective(
            self.wall,
            np.linalg.inv(wall_h),
            size,
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(200, 190, 185),
        )
        on_bench = self._bench_mask(view, K)
        return np.where(on_bench[..., None], bench, wall).astype(np.float32)

    def _bench_mask(self, view: View, K: np.ndarray) -> np.ndarray:
        """Pixels whose ray meets the bench before the wall: ray z < 0 and the hit
        point in front of the wall (both conditions are linear in u, v)."""
        m = geometry.camera_to_world(view.pan, view.tilt) @ np.linalg.inv(K)
        u = np.arange(view.width, dtype=np.float32)[None, :]
        v = np.arange(view.height, dtype=np.float32)[:, None]
        ray_y = m[1, 0] * u + m[1, 1] * v + m[1, 2]
        ray_z = m[2, 0] * u + m[2, 1] * v + m[2, 2]
        wall_y = self.config.bench_y_m[1]
        return (ray_z < 0) & (self.config.rig_height_m * ray_y + wall_y * ray_z < 0)


# -- helpers: placing things ------------------------------------------------------------


def _aim_point(config: WorldConfig, pan: float, tilt: float, height_m: float = 0.0) -> tuple[float, float]:
    """Where the optical axis at (pan, tilt) meets the bench, or the level ``height_m`` above it."""
    direction = geometry.camera_to_world(pan, tilt)[:, 2]
    if direction[2] >= -1e-3:
        raise ValueError(f"pan {pan}°, tilt {tilt}° looks above the bench; tilt must point down")
    t = (config.rig_height_m - height_m) / -direction[2]
    return float(direction[0] * t), float(direction[1] * t)


def _potted_plant(rng: np.random.Generator, plant_id: str, x: float, y: float) -> list[Placed]:
    plant = Plant(Genome.random(rng))
    pot = Prop.random(rng, "pot")
    label = Prop.random(rng, "label")
    return _lying_in_pot(rng, plant_id, plant, pot, label, rng.uniform(0, 2 * math.pi), x, y)


def _lying_in_pot(
    rng: np.random.Generator, plant_id: str, plant: Thing, pot: Prop, label: Prop, offset: float, x: float, y: float
) -> list[Placed]:
    """A plant seen from above in a pot lying on the bench, its label beside the pot at ``offset`` radians."""
    reach = pot.size_m[0] * 0.55 + 0.02
    return [
        Placed(f"{plant_id}/pot", pot, x, y, layer=1),
        Placed(
            f"{plant_id}/label",
            label,
            x + reach * math.cos(offset),
            y + reach * math.sin(offset),
            float(rng.uniform(0, math.pi)),
            layer=1,
        ),
        Placed(plant_id, plant, x, y, float(rng.uniform(0, 2 * math.pi)), is_subject=True, layer=2),
    ]


def _scene_plant(rng: np.random.Generator, config: WorldConfig, plant_id: str, x: float, y: float) -> list[Placed]:
    if config.kind == "photo":
        return _photo_potted_plant(rng, plant_id, *_photo_plant_and_pot(rng, config, False), x, y)
    return _potted_plant(rng, plant_id, x, y)


def _behind_another(aims: dict[str, tuple[float, float]], plant_id: str) -> bool:
    """Whether another roster plant stands in front of this one as the rig sees
    it (nearer by a pot or more, at nearly the same bearing): a side-view plant
    there would be hidden behind its neighbour's leaves."""
    x, y = aims[plant_id]
    return any(
        math.hypot(ox, oy) < math.hypot(x, y) - 0.1 and abs(math.atan2(ox, oy) - math.atan2(x, y)) < 0.14
        for other, (ox, oy) in aims.items()
        if other != plant_id
    )


def _photo_plant_and_pot(rng: np.random.Generator, config: WorldConfig, top_only: bool) -> tuple[PhotoPlant, Prop]:
    """A real plant photo, seen from above or (half the time, unless ``top_only``)
    from the side, and a pot seen the same way."""
    plant = PhotoPlant.random(rng, config.plant_sources, "top" if top_only or rng.random() < 0.5 else "side")
    return plant, Prop.random(rng, "pot" if plant.view == "top" else "side-pot")


def _photo_roster_plant(
    rng: np.random.Generator, config: WorldConfig, plant_id: str, pan: float, tilt: float, top_only: bool
) -> list[Placed]:
    """A roster plant of the photo world, where its stored position points at
    its middle (a side view's middle stands above the bench), nudged a little."""
    plant, pot = _photo_plant_and_pot(rng, config, top_only)
    middle = 0.0 if plant.view == "top" else pot.size_m[1] + plant.sprite(0)[1][1] / 2
    x, y = _aim_point(config, pan, tilt, middle)
    x, y = x + rng.normal(0, config.pot_nudge_m), y + rng.normal(0, config.pot_nudge_m)
    return _photo_potted_plant(rng, plant_id, plant, pot, x, y)


def _photo_potted_plant(
    rng: np.random.Generator, plant_id: str, plant: PhotoPlant, pot: Prop, x: float, y: float
) -> list[Placed]:
    """A real plant photo in a pot: a top view lies on the bench in a pot seen
    from above; a side view stands upright on a pot seen from the side, with a
    stake beside it now and then. A label lies by the pot."""
    label = Prop.random(rng, "label")
    offset = rng.uniform(0, 2 * math.pi)
    if plant.view == "top":
        return _lying_in_pot(rng, plant_id, plant, pot, label, offset, x, y)
    height = pot.size_m[1]
    things = [
        Placed(f"{plant_id}/pot", pot, x, y, layer=3, upright=True),
        Placed(
            f"{plant_id}/label", label, x + 0.08 * math.cos(offset), y - 0.07, float(rng.uniform(0, math.pi)), layer=1
        ),
        Placed(plant_id, plant, x, y + 1e-3, is_subject=True, layer=3, upright=True, base_m=height),
    ]  # on the rim, in full view
    if rng.random() < 0.4:
        side = pot.size_m[0] * rng.uniform(-0.35, 0.35)
        things.append(
            Placed(
                f"{plant_id}/stake",
                Prop.random(rng, "stake"),
                x + side,
                y + 2e-3,
                layer=3,
                upright=True,
                base_m=height * 0.5,
            )
        )
    return things


def _lighting(rng: np.random.Generator, config: WorldConfig) -> Lighting:
    if not config.cluttered:
        return Lighting()
    return Lighting.random_photo(rng) if config.kind == "photo" else Lighting.random(rng)


def _free_spot(
    rng: np.random.Generator, config: WorldConfig, placed: list[Placed], spacing: float
) -> tuple[float, float]:
    """A point on the visible part of the bench at least ``spacing`` from every subject."""
    subjects = [(p.x, p.y) for p in placed if p.is_subject]
    for _ in range(200):
        distance = rng.uniform(1.2, 2.6)
        bearing = math.radians(rng.uniform(-35, 35))
        x, y = distance * math.sin(bearing), distance * math.cos(bearing)
        if all(math.hypot(x - sx, y - sy) >= spacing for sx, sy in subjects):
            return x, y
    return x, y


def _everyday_object(rng: np.random.Generator, thing_id: str, x: float, y: float, is_subject: bool) -> Placed:
    return Placed(
        thing_id, EverydayObject.random(rng), x, y, float(rng.uniform(0, 2 * math.pi)), is_subject=is_subject, layer=2
    )


# A roster's pots stand this far apart, centre to centre (the demo roster: 10° of pan at about a metre).
ROSTER_SPACING_M = (0.16, 0.32)


def _neighbour_spot(rng: np.random.Generator, config: WorldConfig, placed: list[Placed]) -> tuple[float, float]:
    """A free spot a roster's spacing from a thing already placed, along the
    bench's rows or columns as a tray's pots stand; anywhere, for the first."""
    anchors = [(p.x, p.y) for p in placed if "/" not in p.id]  # plants and distractors, not their pots or labels
    if not anchors:
        return _free_spot(rng, config, placed, spacing=0.25)
    for _ in range(50):
        ax, ay = anchors[int(rng.integers(len(anchors)))]
        distance = rng.uniform(*ROSTER_SPACING_M)
        bearing = rng.integers(4) * math.pi / 2 + rng.normal(0, 0.15)
        x, y = ax + distance * math.cos(bearing), ay + distance * math.sin(bearing)
        if all(math.hypot(x - sx, y - sy) >= ROSTER_SPACING_M[0] for sx, sy in anchors):
            return x, y
    return _free_spot(rng, config, placed, spacing=ROSTER_SPACING_M[0])


def _clutter(rng: np.random.Generator, config: WorldConfig, placed: list[Placed]) -> list[Placed]:
    """Props scattered over the bench, kept off the subjects so they stay whole."""
    if not config.cluttered:
        return []
    props = []
    for index in range(config.clutter):
        x, y = _free_spot(rng, config, placed, spacing=0.16)
        thing = _photo_prop(rng) if config.kind == "photo" else Prop.random(rng)
        props.append(Placed(f"prop-{index}", thing, x, y, float(rng.uniform(0, 2 * math.pi)), layer=0))
    return props


def _photo_prop(rng: np.random.Generator) -> Thing:
    """The photo world's clutter: a third green non-plants, a third real photos, a third everyday props."""
    draw = rng.random()
    if draw < 1 / 3:
        return Prop.random(rng, str(rng.choice(GREEN_KINDS)))
    if draw < 2 / 3:
        return PhotoPrint.random(rng)
    return Prop.random(rng, str(rng.choice(KINDS)))


def _bench_texture(rng: np.random.Generator, config: WorldConfig) -> np.ndarray:
    width = int((config.bench_x_m[1] - config.bench_x_m[0]) / config.bench_texel_m)
    depth = int((config.bench_y_m[1] - config.bench_y_m[0]) / config.bench_texel_m)
    return textures.surface(rng, (depth, width), config.cluttered)


def _wall_size(config: WorldConfig) -> tuple[int, int]:
    return (
        int(config.wall_height_m / config.wall_texel_m),
        int((config.bench_x_m[1] - config.bench_x_m[0]) / config.wall_texel_m),
    )


def _wall_texture(rng: np.random.Generator, config: WorldConfig) -> np.ndarray:
    return textures.surface(rng, _wall_size(config), config.cluttered)


def _alpha_hull(sprite: np.ndarray) -> np.ndarray:
    """Convex hull (N×2, sprite pixels) of a sprite's opaque pixels; the sprite's
    centre when nothing is opaque (a seedling not yet up)."""
    points = cv2.findNonZero((sprite[..., 3] > 127).astype(np.uint8))
    if points is None:
        h, w = sprite.shape[:2]
        return np.array([[w / 2, h / 2]])
    hull = cv2.convexHull(points).reshape(-1, 2).astype(float)
    # Pixel (i, j) covers [i, i+1) × [j, j+1): take the hull of the pixel squares.
    return np.vstack([hull + offset for offset in ((0, 0), (1, 0), (0, 1), (1, 1))])


# -- helpers: drawing -------------------------------------------------------------------


def _paint(
    image: np.ndarray | None,
    coverage: np.ndarray | None,
    placed: Placed,
    view: View,
    K: np.ndarray,
    centre: np.ndarray,
    day: int,
    value: float = 1.0,
) -> None:
    """Warp one sprite into the frame (colour into ``image``, or ``value`` into
    ``coverage``) over just the pixels its quad covers."""
    levels = placed.sprite_levels(day)
    origin, axis_u, axis_v = placed.plane_frame(day)
    h_px, w_px = levels[0].shape[:2]
    corners = np.array([origin, origin + axis_u * w_px, origin + axis_u * w_px + axis_v * h_px, origin + axis_v * h_px])
    uv = geometry.project(K, view.pan, view.tilt, centre, corners)
    if np.isnan(uv).any():
        return
    x0, y0 = np.floor(np.maximum(uv.min(axis=0), 0)).astype(int)
    x1 = int(min(math.ceil(uv[:, 0].max()), view.width))
    y1 = int(min(math.ceil(uv[:, 1].max()), view.height))
    if x1 <= x0 or y1 <= y0:
        return
    # The shortest on-screen side picks the level: a foreshortened sprite is
    # minified most across that side, and choosing by the longest one aliases.
    on_screen = min(np.linalg.norm(uv[1] - uv[0]) / w_px, np.linalg.norm(uv[3] - uv[0]) / h_px)
    level = min(len(levels) - 1, max(0, int(math.floor(math.log2(1.0 / on_screen)))) if on_screen < 1 else 0)
    sprite = levels[level]
    scale = np.diag([w_px / sprite.shape[1], h_px / sprite.shape[0], 1.0])
    H = (
        np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
        @ geometry.plane_homography(K, view.pan, view.tilt, centre, origin, axis_u, axis_v)
        @ scale
    )
    warped = cv2.warpPerspective(
        sprite, H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0)
    )
    alpha = warped[..., 3:4].astype(np.float32) / 255.0
    if image is not None:
        roi = image[y0:y1, x0:x1]
        roi *= 1.0 - alpha
        roi += warped[..., :3].astype(np.float32) * alpha
    if coverage is not None:
        roi = coverage[y0:y1, x0:x1]
        roi *= 1.0 - alpha[..., 0]
        roi += value * alpha[..., 0]


def _expose(image: np.ndarray, lighting: Lighting, rng: np.random.Generator | None) -> np.ndarray:
    """Camera response: gain, white balance, vignetting, defocus, sensor noise."""
    h, w = image.shape[:2]
    gain = lighting.gain * (1.0 if rng is None else float(rng.uniform(0.95, 1.05)))
    image *= np.array(lighting.white_balance, np.float32) * gain
    if lighting.vignette:
        image *= (1.0 - lighting.vignette * _radius_squared(w, h))[..., None]
    if lighting.blur_sigma:
        image = cv2.GaussianBlur(image, (0, 0), lighting.blur_sigma * w / 1920)
    if rng is not None and lighting.noise_sigma:
        noise = rng.standard_normal(size=image.shape, dtype=np.float32)
        image += noise * np.float32(lighting.noise_sigma)
    frame = np.clip(image, 0, 255).astype(np.uint8)
    if lighting.jpeg_quality:
        _, encoded = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, lighting.jpeg_quality])
        frame = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
    return frame


@functools.lru_cache(maxsize=8)
def _radius_squared(width: int, height: int) -> np.ndarray:
    """Squared distance from the image centre, 0 there and 1 in the corners."""
    yy = (np.arange(height, dtype=np.float32)[:, None] - height / 2) / (height / 2)
    xx = (np.arange(width, dtype=np.float32)[None, :] - width / 2) / (width / 2)
    return (xx**2 + yy**2) / 2
