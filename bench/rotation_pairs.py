"""Pairs of views with an exactly known offset label, for measuring the
offset labeller (rig/offsets.py) without a simulator in the loop.

A camera that only turns about its centre sees every scene point, at any
depth, moved by one homography H = K₂·R·K₁⁻¹ (R the rotation between the two
views, K₁, K₂ their camera matrices — they may be two different cameras). So
any pan/tilt/roll view can be rendered from one wide "canvas" image (itself a
view of the scene) by a warp, and where the centred view's centre lands in the
offset view follows from H alone, whatever the scene looks like.

Scenes are made of real photographs (those scikit-image ships, and the
project's shared plant photos when present): "cluttered" is a collage over a
textured ground, "plain" one object on a smooth, nearly uniform surface,
"blank" the surface alone (nothing to match: every label must be refused).
Each view gets its own exposure, sensor noise and JPEG compression.

``sim_world_pair`` takes the pair from the project's simulated world
(rig/sim/world.py) instead: its camera is the same pinhole on the same head,
so the same geometry gives its exact answer.

Pixel coordinates are edge-based, as in rig/offsets.py: the centre of a W×H
image is (W/2, H/2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from rig.calibration import geometry

SCENES = ("cluttered", "plain", "blank")
SHARED_PLANTS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "arabidopsis-topview"
PHOTO_NAMES = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "retina",
    "immunohistochemistry",
    "hubble_deep_field",
    "coins",
    "page",
    "camera",
    "moon",
    "clock",
)
GROUND_NAMES = ("brick", "gravel", "grass")


@dataclass(frozen=True)
class View:
    """A pinhole camera's view: image size, focal length in pixels and pointing."""

    width: int
    height: int
    focal_px: float
    pan: float = 0.0  # degrees, right positive
    tilt: float = 0.0  # degrees, up positive
    roll: float = 0.0  # degrees about the optical axis (a hand-held phone)
    cx: float | None = None  # principal point, edge-based; None = the image centre
    cy: float | None = None
    k1: float = 0.0  # radial lens distortion, the first term of OpenCV's model

    def camera_matrix(self) -> np.ndarray:
        cx = self.width / 2.0 if self.cx is None else self.cx
        cy = self.height / 2.0 if self.cy is None else self.cy
        return np.array([[self.focal_px, 0.0, cx], [0.0, self.focal_px, cy], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation, roll applied in the camera's own frame."""
        r = math.radians(self.roll)
        roll = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
        return geometry.camera_to_world(self.pan, self.tilt) @ roll

    @property
    def centre(self) -> tuple[float, float]:
        return self.width / 2.0, self.height / 2.0

    def distort(self, points: np.ndarray) -> np.ndarray:
        """Pixels of an ideal pinhole (N×2) -> where this lens images them."""
        K = self.camera_matrix()
        ideal = (np.asarray(points, float) - K[:2, 2]) / self.focal_px
        radial = 1.0 + self.k1 * np.sum(ideal**2, axis=1, keepdims=True)
        return ideal * radial * self.focal_px + K[:2, 2]

    def undistort(self, points: np.ndarray) -> np.ndarray:
        """The inverse of ``distort``, by fixed-point iteration (converges for
        the mild distortion of a long lens in a few rounds)."""
        K = self.camera_matrix()
        seen = (np.asarray(points, float) - K[:2, 2]) / self.focal_px
        ideal = seen.copy()
        for _ in range(20 if self.k1 else 0):
            ideal = seen / (1.0 + self.k1 * np.sum(ideal**2, axis=1, keepdims=True))
        return ideal * self.focal_px + K[:2, 2]


def homography_between(source: View, target: View) -> np.ndarray:
    """Maps edge-based pixels of ``source`` to those of ``target``."""
    relative = target.rotation().T @ source.rotation()
    return target.camera_matrix() @ relative @ np.linalg.inv(source.camera_matrix())


def edge_to_opencv(homography: np.ndarray) -> np.ndarray:
    """The same map in OpenCV's centre-based pixels (for cv2.warpPerspective)."""
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    return np.linalg.inv(shift) @ homography @ shift


def true_landing(centred: View, offset: View) -> tuple[float, float]:
    """Where the centred view's centre lands in the offset view (edge-based px),
    through both lenses."""
    u, v, w = homography_between(centred, offset) @ np.array([*centred.undistort([centred.centre])[0], 1.0])
    ((u, v),) = offset.distort([[u / w, v / w]])
    return float(u), float(v)


def true_offset(centred: View, offset: View) -> tuple[float, float]:
    """The exact label (x_px, y_px) of the labels CSV (docs/conventions.md, Labels CSV)."""
    u, v = true_landing(centred, offset)
    return u - offset.width / 2.0, offset.height / 2.0 - v


@dataclass(frozen=True)
class Pair:
    """Two rendered views of one scene and what they are."""

    centred: np.ndarray
    offset: np.ndarray
    centred_view: View
    offset_view: View
    scene: str

    @property
    def truth(self) -> tuple[float, float]:
        return true_offset(self.centred_view, self.offset_view)


def canvas_for(views: list[View], reference: View) -> View:
    """A view pointing like ``reference`` that sees everything ``views`` see,
    at the finest of their focal lengths (so rendering never magnifies)."""
    focal = max(view.focal_px for view in views)
    base = replace(reference, width=1, height=1, focal_px=focal, roll=0.0, cx=0.0, cy=0.0)
    corners = []
    for view in views:
        box = view.undistort([[0, 0], [view.width, 0], [0, view.height], [view.width, view.height]])
        mapped = np.c_[box, np.ones(4)] @ homography_between(view, base).T
        corners.append(mapped[:, :2] / mapped[:, 2:3])
    corners = np.concatenate(corners)
    margin = 8.0
    low, high = corners.min(axis=0) - margin, corners.max(axis=0) + margin
    width, height = (int(math.ceil(v)) for v in high - low)
    return replace(base, width=width, height=height, cx=-low[0], cy=-low[1])


def render(canvas_image: np.ndarray, canvas: View, view: View) -> np.ndarray:
    """What ``view`` sees of the scene painted on ``canvas`` (a pinhole canvas)."""
    if not view.k1:
        homography = edge_to_opencv(homography_between(canvas, view))
        return cv2.warpPerspective(
            canvas_image, homography, (view.width, view.height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
    # Through a lens: each pixel's centre, undistorted, then carried onto the canvas.
    xs, ys = np.meshgrid(np.arange(view.width) + 0.5, np.arange(view.height) + 0.5)
    ideal = view.undistort(np.c_[xs.ravel(), ys.ravel()])
    mapped = np.c_[ideal, np.ones(len(ideal))] @ homography_between(view, canvas).T
    source = (mapped[:, :2] / mapped[:, 2:3] - 0.5).astype(np.float32).reshape(view.height, view.width, 2)
    return cv2.remap(canvas_image, source[..., 0], source[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def expose(image: np.ndarray, rng: np.random.Generator, jpeg_quality: int = 92) -> np.ndarray:
    """One exposure: gain and offset drift, sensor noise, JPEG compression."""
    gain, bias = rng.uniform(0.88, 1.12), rng.uniform(-8.0, 8.0)
    noisy = image.astype(np.float32) * gain + bias + rng.normal(0.0, 2.0, image.shape).astype(np.float32)
    ok, encoded = cv2.imencode(
        ".jpg", np.clip(noisy, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
    )
    assert ok, "OpenCV could not encode a JPEG"
    return cv2.imdecode(encoded, cv2.IMREAD_COLOR)


class PhotoLibrary:
    """Real photographs to build scenes from, loaded once."""

    def __init__(self) -> None:
        from skimage import data  # scikit-image ships these photos in its wheel

        def bgr(image: np.ndarray) -> np.ndarray:
            image = np.asarray(image)
            if image.ndim == 2:
                return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            return cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR)

        self.photos = [bgr(getattr(data, name)()) for name in PHOTO_NAMES]
        self.grounds = [bgr(getattr(data, name)()) for name in GROUND_NAMES]
        self.plants = [
            image
            for image in (cv2.imread(str(path)) for path in sorted(SHARED_PLANTS.glob("*.jpg")))
            if image is not None
        ]

    def objects(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(image, mask) subjects: plants cut from their black padding, photos,
        and a smooth bottle with a small label (little for SIFT to hold on to)."""
        cut = [(plant, _plant_mask(plant)) for plant in self.plants]
        whole = [(photo, np.full(photo.shape[:2], 255, np.uint8)) for photo in self.photos[:4]]
        return cut + whole + [_bottle(self.photos[PHOTO_NAMES.index("page")])]


def _plant_mask(plant: np.ndarray) -> np.ndarray:
    """The plant without the black padding around it."""
    value = cv2.cvtColor(plant, cv2.COLOR_BGR2HSV)[..., 2]
    mask = (value > 40).astype(np.uint8) * 255
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))


def _bottle(label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A shaded cylinder, 360×140 px, with a strip of printed text as its label."""
    height, width = 360, 140
    xs = np.linspace(-1.0, 1.0, width, dtype=np.float32)
    shade = 0.55 + 0.45 * np.sqrt(1.0 - xs**2)
    bottle = (np.tile(shade[None, :, None], (height, 1, 1)) * (60.0, 140.0, 40.0)).astype(np.uint8)
    bottle[150:230, 10:130] = cv2.resize(label[40:120, 100:250], (120, 80), interpolation=cv2.INTER_AREA)
    mask = np.zeros((height, width), np.uint8)
    cv2.rectangle(mask, (0, 60), (width - 1, height - 1), 255, -1)
    cv2.rectangle(mask, (45, 0), (95, 60), 255, -1)
    return bottle, mask


def paste(
    canvas: np.ndarray, image: np.ndarray, mask: np.ndarray, centre: tuple[float, float], scale: float, angle: float
) -> None:
    """Paste ``image`` (where ``mask``) onto ``canvas``, turned and scaled about its centre."""
    h, w = image.shape[:2]
    matrix = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle, scale)
    matrix[:, 2] += np.asarray(centre) - (w / 2.0, h / 2.0)
    corners = np.c_[[[0, 0], [w, 0], [0, h], [w, h]], np.ones(4)] @ matrix.T
    x0, y0 = np.maximum(np.floor(corners.min(axis=0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(corners.max(axis=0)).astype(int), (canvas.shape[1], canvas.shape[0]))
    if x1 <= x0 or y1 <= y0:
        return
    matrix[:, 2] -= (x0, y0)  # warp only the box the image covers
    size = (int(x1 - x0), int(y1 - y0))
    warped = cv2.warpAffine(image, matrix, size, flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(mask, matrix, size, flags=cv2.INTER_LINEAR).astype(np.float32)[..., None] / 255
    region = canvas[y0:y1, x0:x1]
    region[:] = (region * (1 - alpha) + warped * alpha).astype(np.uint8)


def cluttered_canvas(
    library: PhotoLibrary, size: tuple[int, int], subject: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """A textured ground covered with photographs at random places, sizes and
    turns. Nothing repeats (no tiling, each photo once): real clutter does not,
    and repeats would hand the thesis's mean method false matches."""
    width, height = size
    ground = library.grounds[rng.integers(len(library.grounds))]
    canvas = cv2.resize(ground[:, :: rng.choice([-1, 1])], size, interpolation=cv2.INTER_CUBIC)
    count = min(len(library.photos), max(6, int(width * height / 250_000)))
    for index in rng.permutation(len(library.photos))[:count]:
        photo = library.photos[index]
        centre = (rng.uniform(0, width), rng.uniform(0, height))
        paste(
            canvas,
            photo,
            np.full(photo.shape[:2], 255, np.uint8),
            centre,
            rng.uniform(0.6, 1.6),
            rng.uniform(-180, 180),
        )
    image, mask = library.objects()[rng.integers(len(library.objects()))]
    paste(canvas, image, mask, subject, rng.uniform(0.6, 1.2), rng.uniform(-180, 180))
    return canvas


def blank_canvas(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A smooth, nearly uniform surface, lit a little unevenly."""
    width, height = size
    colour = rng.uniform(150, 235, 3)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    shade = 1.0 - 0.15 * (((xs - width / 2) / width) ** 2 + ((ys - height / 2) / height) ** 2)
    return (shade[..., None] * colour).clip(0, 255).astype(np.uint8)


def plain_canvas(
    library: PhotoLibrary,
    size: tuple[int, int],
    subject: tuple[float, float],
    subject_px: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """One object (about ``subject_px`` across) on a smooth, nearly uniform surface."""
    canvas = blank_canvas(size, rng)
    image, mask = library.objects()[rng.integers(len(library.objects()))]
    scale = subject_px / max(image.shape[:2]) * rng.uniform(0.8, 1.25)
    paste(canvas, image, mask, subject, scale, rng.uniform(-180, 180))
    return canvas


@dataclass(frozen=True)
class Setup:
    """One kind of pair: the two cameras and how far apart the views may be."""

    name: str
    centred: View  # size and focal length (its pointing is drawn per pair)
    offset: View
    max_pan: float = 8.0
    max_tilt: float = 5.0
    max_roll: float = 0.0  # hand-held cameras roll a little between shots
    base_tilt: tuple[float, float] = (-30.0, 10.0)  # where the head points for the centred view


def rig_view(width: int, height: int) -> View:
    """The seed rig's camera (f ≈ 4800 px at 1920 wide) at another resolution."""
    return View(width, height, 4800.0 * width / 1920.0)


def phone_view(width: int, height: int, equivalent_mm: float = 26.0) -> View:
    """A phone camera with a 4:3 sensor and a lens of the given 35 mm-equivalent
    focal length (26 mm: a main camera, 52 mm: a 2× telephoto)."""
    return View(width, height, equivalent_mm / 34.6 * width)


SETUPS = {
    "rig 1280×720": Setup("rig 1280×720", rig_view(1280, 720), rig_view(1280, 720)),
    "rig 1920×1080": Setup("rig 1920×1080", rig_view(1920, 1080), rig_view(1920, 1080)),
    "rig 1280×720, lens k1 = -0.2": Setup(
        "rig 1280×720, lens k1 = -0.2", replace(rig_view(1280, 720), k1=-0.2), replace(rig_view(1280, 720), k1=-0.2)
    ),
    "phone 2048×1536": Setup(
        "phone 2048×1536",
        phone_view(2048, 1536),
        phone_view(2048, 1536),
        max_pan=15.0,
        max_tilt=10.0,
        max_roll=3.0,
        base_tilt=(-45.0, 0.0),
    ),
    "phone 1000×750": Setup(
        "phone 1000×750",
        phone_view(1000, 750),
        phone_view(1000, 750),
        max_pan=15.0,
        max_tilt=10.0,
        max_roll=3.0,
        base_tilt=(-45.0, 0.0),
    ),
    "phone 2048×1536 → phone 1000×750": Setup(
        "phone 2048×1536 → phone 1000×750",
        phone_view(2048, 1536),
        phone_view(1000, 750),
        max_pan=15.0,
        max_tilt=10.0,
        max_roll=3.0,
        base_tilt=(-45.0, 0.0),
    ),
    "phone 2048×1536 (2× tele) → rig 1920×1080": Setup(
        "phone 2048×1536 (2× tele) → rig 1920×1080", phone_view(2048, 1536, 52.0), rig_view(1920, 1080), max_roll=3.0
    ),
    "rig 1920×1080 → phone 1000×750 (2× tele)": Setup(
        "rig 1920×1080 → phone 1000×750 (2× tele)", rig_view(1920, 1080), phone_view(1000, 750, 52.0), max_roll=3.0
    ),
}


def make_pair(setup: Setup, scene: str, rng: np.random.Generator, library: PhotoLibrary) -> Pair:
    """A random pair of views, as ``setup`` allows, of a fresh random scene."""
    pan0, tilt0 = rng.uniform(-20.0, 20.0), rng.uniform(*setup.base_tilt)
    centred = replace(setup.centred, pan=pan0, tilt=tilt0, roll=rng.uniform(-1, 1) * setup.max_roll)
    offset = replace(
        setup.offset,
        pan=pan0 + rng.uniform(-1, 1) * setup.max_pan,
        tilt=tilt0 + rng.uniform(-1, 1) * setup.max_tilt,
        roll=rng.uniform(-1, 1) * setup.max_roll,
    )
    return render_pair(centred, offset, scene, rng, library)


def render_pair(centred: View, offset: View, scene: str, rng: np.random.Generator, library: PhotoLibrary) -> Pair:
    """Two exposures of a fresh random scene, seen by ``centred`` and ``offset``."""
    centred_image, offset_image = render_views([centred, offset], scene, rng, library)
    return Pair(centred_image, offset_image, centred, offset, scene)


def render_views(views: list[View], scene: str, rng: np.random.Generator, library: PhotoLibrary) -> list[np.ndarray]:
    """One exposure per view of one fresh random scene; the subject sits at
    the centre of the first view (the centred one)."""
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; allowed: {', '.join(SCENES)}")
    centred = views[0]
    canvas = canvas_for(views, replace(centred, roll=0.0))
    u, v, w = homography_between(centred, canvas) @ np.array([*centred.centre, 1.0])
    subject, size = (u / w, v / w), (canvas.width, canvas.height)
    if scene == "cluttered":
        canvas_image = cluttered_canvas(library, size, subject, rng)
    elif scene == "blank":
        canvas_image = blank_canvas(size, rng)
    else:
        subject_px = 0.35 * min(centred.width, centred.height) * canvas.focal_px / centred.focal_px
        canvas_image = plain_canvas(library, size, subject, subject_px, rng)
    return [expose(render(canvas_image, canvas, view), rng) for view in views]


def sim_world_pair(
    world, subject_id: str, day: int, pan: float, tilt: float, width: int, height: int, rng: np.random.Generator
) -> Pair:
    """The centred view frames ``subject_id`` (the world's own centring pose);
    the offset view is turned by (pan, tilt) degrees from it. The world's
    camera matrix puts the principal point at (W/2, H/2) of OpenCV's
    centre-based pixels, which is half a pixel on in edge-based ones."""
    from rig.sim.world import View as WorldView  # the simulator is needed only here

    pan0, tilt0 = world.centring_pose(subject_id, day)
    views = []
    for view_pan, view_tilt in ((pan0, tilt0), (pan0 + pan, tilt0 + tilt)):
        seen = WorldView(view_pan, view_tilt, 0, width, height)
        K = world.camera_matrix(seen)
        views.append(
            (
                world.render(seen, day, rng),
                View(
                    width, height, float(K[0, 0]), view_pan, view_tilt, cx=float(K[0, 2]) + 0.5, cy=float(K[1, 2]) + 0.5
                ),
            )
        )
    scene = "cluttered" if world.config.cluttered else "plain"
    return Pair(views[0][0], views[1][0], views[0][1], views[1][1], f"sim {scene}")
