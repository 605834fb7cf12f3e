"""The capture program (thesis 3.1): an operator centres an object and picks the
zoom that frames it; the rig then visits random offsets around the centred pose,
captures each, labels it against the centred image (rig/offsets.py) and makes
one labels-CSV row per image (SPEC §7, rig/labels.py). Halfway the operator
turns the object round and the process repeats (two angles per object).

Who the operator is does not matter here: a person at the terminal
(``TerminalOperator``: jog keys, a live preview image file) or, on the
simulated rig, the world's truth (rig/synth.py). Captures are made at zoom
level 0, as on the thesis rig, whose lens was fixed; the zoom column is the
level the operator chose for the centred image, inherited by its offset images
(thesis 3.1.1; training applies it only near the centre).

Nothing is dropped silently and no label is made up: an offset whose label
cannot be measured is reported and a new offset is tried in its place.

Data set layout (docs/datasets.md): ``labels.csv`` with image paths relative
to the folder, ``images/<scene>/<object>_<angle>_<k>.png`` (k = 0 is the
centred image) and, where the rig is simulated, ``masks/`` mirroring
``images/`` with the subject's 0/255 saliency mask.
"""

from __future__ import annotations

import math
import os
import select
import termios
import tty
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

import cv2
import numpy as np
from PIL import Image

from rig.files import atomic_write_image
from rig.gimbals.base import GimbalLimits, LimitError
from rig.labels import LabelRow, read_labels, resolve_image
from rig.offsets import (Features, OffsetEstimate, OffsetSettings, detect_features, estimate_from_matches,
                         match_features)
from rig.problems import Problem
from rig.rig import Pose, Rig
from rig.zoom import Z_MAX, window_fraction


class CollectionAborted(Exception):
    """The operator stopped the capture program (q, or the key input ended)."""


class ObjectUnusable(Exception):
    """The operator cannot centre or frame this object; the reason says why."""


@dataclass(frozen=True)
class Centring:
    """What the operator settled on: the centred pose and the zoom level of the optimal view."""

    pan: float
    tilt: float
    zoom: int


class Operator(Protocol):
    def centre(self, rig: Rig, object_id: str) -> Centring:
        """Centre the object (the rig is left at the centred pose) and pick its zoom."""

    def rotate(self, object_id: str, angle: int, angles: int) -> None:
        """Turn the object by one share of a full turn before angle number ``angle``."""


class Witness(Protocol):
    """What a simulator knows about the rig's current view of the subject."""

    def offset(self) -> tuple[float, float]:
        """Where the subject's centre truly is in the current view, as (dx, dy) (SPEC §2)."""

    def mask(self) -> np.ndarray:
        """The subject's uint8 0/255 saliency mask."""


Labeller = Callable[[np.ndarray, np.ndarray], OffsetEstimate]


class SiftLabeller:
    """``estimate_offset`` with the centred image's features found once: every
    offset image of one centred image is matched against the same features."""

    def __init__(self, settings: OffsetSettings = OffsetSettings()):
        self.settings = settings
        self._centred: np.ndarray | None = None
        self._features: Features | None = None

    def __call__(self, centred: np.ndarray, offset: np.ndarray) -> OffsetEstimate:
        if centred is not self._centred:
            self._features = detect_features(centred, self.settings, "centred image")
            self._centred = centred
        found = detect_features(offset, self.settings, "offset image")
        return estimate_from_matches(match_features(self._features, found, self.settings), settings=self.settings)


@dataclass(frozen=True)
class ObjectInfo:
    """What the rows say about the object besides its labels."""

    object_id: str
    scene_id: str
    subset: str = "train"
    is_plant: bool = False
    source: str = "rig"


@dataclass(frozen=True)
class OffsetBounds:
    """The ± degrees around the centred pose that offsets are drawn from
    (uniformly, within the gimbal's limits). Either given, or worked out from
    the camera matrix so that the centred point lands within ``reach`` of the
    image centre (1 = the edge). A pan seen by a tilted camera moves the image
    by about cos(tilt) as much, so the pan bound grows by 1 / cos(tilt)."""

    pan: float | None = None
    tilt: float | None = None
    reach: float = 0.9

    def resolve(self, camera_matrix: np.ndarray | None, width: int, height: int,
                centred_tilt: float) -> tuple[float, float]:
        if self.pan is not None and self.tilt is not None:
            return self.pan, self.tilt
        if camera_matrix is None:
            raise ValueError("offset bounds need degrees or a camera matrix to work them out from")
        pan = math.degrees(math.atan(self.reach * width / 2 / camera_matrix[0, 0]))
        pan /= max(math.cos(math.radians(centred_tilt)), 0.25)
        tilt = math.degrees(math.atan(self.reach * height / 2 / camera_matrix[1, 1]))
        return (self.pan if self.pan is not None else pan), (self.tilt if self.tilt is not None else tilt)


@dataclass(frozen=True)
class CollectSettings:
    offsets: int = 12  # K offset images per angle
    angles: int = 2  # the object is turned by a full turn / angles between them
    attempts: int = 5  # offsets tried in place of one whose label cannot be measured
    bounds: OffsetBounds = OffsetBounds()


class Layout:
    """Where a data set's files go, and how images are stored: resized to
    ``store_size`` (width, height) when given (labels are normalised, so they
    do not change; the pixel offsets are scaled with the image)."""

    def __init__(self, root: Path, store_size: tuple[int, int] | None = None,
                 finish: Callable[[np.ndarray], np.ndarray] | None = None):
        self.root = Path(root)
        self.store_size = store_size
        self.finish = finish  # last touch on a stored image (e.g. JPEG artefacts)

    @property
    def csv(self) -> Path:
        return self.root / "labels.csv"

    @staticmethod
    def image_name(scene_id: str, object_id: str, angle: int, k: int) -> str:
        return f"images/{scene_id}/{object_id}_{angle}_{k}.png"

    @staticmethod
    def mask_name(image_name: str) -> str:
        return "masks/" + image_name.removeprefix("images/")

    def size_of(self, frame: np.ndarray) -> tuple[int, int]:
        return self.store_size or (frame.shape[1], frame.shape[0])

    def save_image(self, name: str, frame: np.ndarray) -> None:
        stored = self._resized(frame, cv2.INTER_AREA)
        atomic_write_image(self.root / name, self.finish(stored) if self.finish else stored)

    def save_mask(self, image_name: str, mask: np.ndarray) -> None:
        # Area-average then threshold: a resized mask stays 0/255 and keeps its outline.
        stored = self._resized(mask, cv2.INTER_AREA)
        atomic_write_image(self.root / self.mask_name(image_name), np.where(stored >= 128, 255, 0).astype(np.uint8))

    def _resized(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        if self.store_size is None or self.store_size == (image.shape[1], image.shape[0]):
            return image
        return cv2.resize(image, self.store_size, interpolation=interpolation)


@dataclass
class ObjectResult:
    rows: list[LabelRow] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    wanted: int = 0  # images the settings asked for
    failed_attempts: int = 0  # offsets whose label could not be measured

    @property
    def complete(self) -> bool:
        return len(self.rows) == self.wanted


@dataclass
class _Session:
    """One object's capture: everything the steps below share."""

    rig: Rig
    operator: Operator
    info: ObjectInfo
    settings: CollectSettings
    layout: Layout
    rng: np.random.Generator
    labeller: Labeller
    camera_matrix: np.ndarray | None
    witness: Witness | None
    on_image: Callable[[], None]
    result: ObjectResult


def collect_object(rig: Rig, operator: Operator, info: ObjectInfo, settings: CollectSettings, layout: Layout,
                   rng: np.random.Generator, *, labeller: Labeller | None = None,
                   camera_matrix: np.ndarray | None = None, witness: Witness | None = None,
                   on_image: Callable[[], None] = lambda: None) -> ObjectResult:
    """Capture and label one object at every angle; the images are written as
    they are taken, the rows are returned (the caller writes the CSV)."""
    session = _Session(rig, operator, info, settings, layout, rng, labeller or SiftLabeller(), camera_matrix,
                       witness, on_image, ObjectResult(wanted=settings.angles * (settings.offsets + 1)))
    for angle in range(settings.angles):
        if angle:
            operator.rotate(info.object_id, angle, settings.angles)
        try:
            centring = operator.centre(rig, info.object_id)
        except ObjectUnusable as error:
            session.result.problems.append(Problem(info.object_id, f"angle {angle}: not collected: {error}",
                                                   item=info.scene_id))
            continue
        _collect_angle(session, angle, centring)
    return session.result


def _collect_angle(session: _Session, angle: int, centring: Centring) -> None:
    rig, settings = session.rig, session.settings
    pose = rig.move_to(centring.pan, centring.tilt, 0)
    centred = rig.frame()
    centred_name = session.layout.image_name(session.info.scene_id, session.info.object_id, angle, 0)
    _store(session, centred_name, centred, (0.0, 0.0), centring.zoom)
    bounds = settings.bounds.resolve(session.camera_matrix, centred.shape[1], centred.shape[0], pose.tilt)
    for k in range(1, settings.offsets + 1):
        name = session.layout.image_name(session.info.scene_id, session.info.object_id, angle, k)
        if not _collect_offset(session, name, centred, centred_name, pose, bounds, centring.zoom):
            # So many misses in a row say the view itself gives SIFT too little to match.
            session.result.problems.append(Problem(
                name, f"angle {angle} stopped with {k - 1} of {settings.offsets} offset images: none of "
                      f"{settings.attempts} offsets in a row could be labelled (see the problems above)",
                item=session.info.object_id))
            break
    rig.move_to(pose.pan, pose.tilt, 0)  # back to the centre, ready for the object to be turned


def _collect_offset(session: _Session, name: str, centred: np.ndarray, centred_name: str, pose: Pose,
                    bounds: tuple[float, float], zoom: int) -> bool:
    """Try offsets until one gets a label (thesis 3.1: 'move the camera to a
    different position and try again'); every failure is reported."""
    for attempt in range(1, session.settings.attempts + 1):
        pan, tilt = _random_offset(session.rng, pose, bounds, session.rig.gimbal.limits)
        reached = session.rig.move_to(pan, tilt, 0)
        frame = session.rig.frame()
        estimate = session.labeller(centred, frame)
        reason = estimate.reason if not estimate.ok else _truth_problem(session.witness)
        if not reason:
            _store(session, name, frame, (estimate.dx, estimate.dy), zoom, centred_name, estimate)
            return True
        session.result.failed_attempts += 1
        session.result.problems.append(Problem(
            name, f"attempt {attempt} at pan {reached.pan:+.3f}°, tilt {reached.tilt:+.3f}° "
                  f"(centred at {pose.pan:+.3f}°, {pose.tilt:+.3f}°): no label: {reason}",
            item=session.info.object_id))
    return False


def _random_offset(rng: np.random.Generator, pose: Pose, bounds: tuple[float, float],
                   limits: GimbalLimits) -> tuple[float, float]:
    """Uniform in the bounds around the centred pose, clipped to the gimbal's limits."""
    pan_lo, pan_hi = max(pose.pan - bounds[0], limits.pan_min), min(pose.pan + bounds[0], limits.pan_max)
    tilt_lo, tilt_hi = max(pose.tilt - bounds[1], limits.tilt_min), min(pose.tilt + bounds[1], limits.tilt_max)
    return float(rng.uniform(pan_lo, pan_hi)), float(rng.uniform(tilt_lo, tilt_hi))


def _truth_problem(witness: Witness | None) -> str:
    """On the simulated rig: a label whose subject has left the frame is no label."""
    if witness is None:
        return ""
    dx, dy = witness.offset()
    if abs(dx) > 1 or abs(dy) > 1:
        return f"the subject's centre is outside the frame (true dx = {dx:+.3f}, dy = {dy:+.3f})"
    return ""


def _store(session: _Session, name: str, frame: np.ndarray, offset: tuple[float, float], zoom: int,
           centred_name: str = "", estimate: OffsetEstimate | None = None) -> None:
    """Write the image (and, when simulated, its mask) and make its row."""
    layout, info = session.layout, session.info
    width, height = layout.size_of(frame)
    truth = session.witness.offset() if session.witness else (None, None)
    layout.save_image(name, frame)
    if session.witness:
        layout.save_mask(name, session.witness.mask())
    session.result.rows.append(LabelRow.from_pixels(
        image=name, object_id=info.object_id, scene_id=info.scene_id, subset=info.subset, is_plant=info.is_plant,
        x_px=offset[0] * width / 2, y_px=offset[1] * height / 2, width=width, height=height, zoom=zoom,
        source=info.source, true_dx=truth[0], true_dy=truth[1], centred_image=centred_name,
        matches=estimate.matches if estimate else None, inliers=estimate.inliers if estimate else None))
    session.on_image()


# -- the operator at the terminal ------------------------------------------------------

STEP_SIZES = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)  # degrees per jog key press
MOVES = {"up": (0, 1), "w": (0, 1), "down": (0, -1), "s": (0, -1),
         "left": (-1, 0), "a": (-1, 0), "right": (1, 0), "d": (1, 0)}
HELP_LINE = ("arrows/WASD move, +/- step size, z/x zoom preview in/out, Enter accepts, q quits")


class KeySource(Protocol):
    def next_key(self) -> str:
        """The next key: 'up', 'down', 'left', 'right', 'enter', or the character typed."""


class LineKeys:
    """Keys from a stream that is not a terminal, one per line (``right``, ``d``,
    ``+``, ``enter`` or an empty line, ``q``), so the program can be scripted."""

    def __init__(self, stream: IO[str]):
        self.stream = stream

    def next_key(self) -> str:
        line = self.stream.readline()
        if not line:
            raise CollectionAborted("the key input ended before the object was centred")
        key = line.strip().lower()
        return key or "enter"


class TerminalKeys:
    """Single key presses from a terminal in cbreak mode (arrow keys arrive as
    escape sequences). Use as a context manager so the terminal is restored."""

    ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}

    def __init__(self, stream: IO[str]):
        self.fd = stream.fileno()
        self._saved = None

    def __enter__(self) -> "TerminalKeys":
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        return self

    def __exit__(self, *exc) -> None:
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)

    def next_key(self) -> str:
        char = os.read(self.fd, 1).decode(errors="replace")
        if char == "\x1b" and self._more():
            sequence = os.read(self.fd, 2).decode(errors="replace")
            return self.ARROWS.get(sequence[-1:], "escape")
        if char in ("\r", "\n"):
            return "enter"
        if char == "\x04":  # Ctrl-D
            raise CollectionAborted("input closed")
        return char.lower()

    def _more(self) -> bool:
        return bool(select.select([self.fd], [], [], 0.05)[0])


@contextmanager
def keys_from(stream: IO[str]) -> Iterator[KeySource]:
    """Key presses from a terminal, else key lines from a script or pipe."""
    if stream.isatty():
        with TerminalKeys(stream) as keys:
            yield keys
    else:
        yield LineKeys(stream)


class TerminalOperator:
    """A person centring the object with jog keys while watching ``preview``,
    an image file rewritten (atomically, so a viewer never reads half of it)
    after every key: the live frame, a cross at the centre and the n × 5 %
    crop of the zoom level being previewed, with what is outside it dimmed."""

    def __init__(self, keys: KeySource, preview: Path, say: Callable[[str], None] = print,
                 step: float = 1.0, zoom: int = 0):
        self.keys = keys
        self.preview = Path(preview)
        self.say = say
        self.step_index = int(np.argmin([abs(s - step) for s in STEP_SIZES]))
        self.zoom = zoom

    @property
    def step(self) -> float:
        return STEP_SIZES[self.step_index]

    def centre(self, rig: Rig, object_id: str) -> Centring:
        self.say(f"centre {object_id} and pick its zoom: {HELP_LINE}; the preview is {self.preview}")
        pose = rig.move_to(*rig.gimbal.position(), 0)
        while True:
            write_preview(self.preview, rig.frame(), pose, self.zoom, self.step)
            key = self.keys.next_key()
            if key == "enter":
                self.say(f"{object_id}: centred at pan {pose.pan:+.3f}°, tilt {pose.tilt:+.3f}°, zoom {self.zoom}")
                return Centring(pose.pan, pose.tilt, self.zoom)
            pose = self._apply(key, rig, pose)

    def _apply(self, key: str, rig: Rig, pose: Pose) -> Pose:
        if key in MOVES:
            east, north = MOVES[key]
            try:
                return rig.move_to(pose.pan + east * self.step, pose.tilt + north * self.step, 0)
            except LimitError as error:
                self.say(f"not moved: {error}")
        elif key in ("+", "="):
            self.step_index = min(self.step_index + 1, len(STEP_SIZES) - 1)
            self.say(f"step {self.step}°")
        elif key in ("-", "_"):
            self.step_index = max(self.step_index - 1, 0)
            self.say(f"step {self.step}°")
        elif key in ("z", "x"):
            self.zoom = min(max(self.zoom + (1 if key == "z" else -1), 0), Z_MAX)
            self.say(f"zoom preview {self.zoom} ({self.zoom * 5} % crop from each edge)")
        elif key == "q":
            raise CollectionAborted("the operator quit")
        else:
            self.say(f"unknown key {key!r}: {HELP_LINE}")
        return pose

    def rotate(self, object_id: str, angle: int, angles: int) -> None:
        self.say(f"turn {object_id} by {360 // angles}° where it stands (angle {angle + 1} of {angles}), "
                 f"then press Enter (q quits)")
        while (key := self.keys.next_key()) != "enter":
            if key == "q":
                raise CollectionAborted("the operator quit")


def write_preview(path: Path, frame: np.ndarray, pose: Pose, zoom: int, step: float) -> None:
    """The live view with the zoom window and a status line, at most 1280 wide."""
    scale = min(1.0, 1280 / frame.shape[1])
    image = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else frame.copy()
    height, width = image.shape[:2]
    keep = window_fraction(zoom)
    x0, y0 = round(width * (1 - keep) / 2), round(height * (1 - keep) / 2)
    outside = np.ones((height, width), bool)
    outside[y0:height - y0, x0:width - x0] = False
    image[outside] = (image[outside] * 0.45).astype(np.uint8)
    cv2.rectangle(image, (x0, y0), (width - x0 - 1, height - y0 - 1), (0, 255, 255), 1)
    cx, cy, arm = width // 2, height // 2, max(6, width // 40)
    cv2.line(image, (cx - arm, cy), (cx + arm, cy), (0, 0, 255), 1)
    cv2.line(image, (cx, cy - arm), (cx, cy + arm), (0, 0, 255), 1)
    status = f"pan {pose.pan:+.2f}  tilt {pose.tilt:+.2f}  step {step:g}  zoom {zoom}"
    cv2.putText(image, status, (6, max(14, height // 20)), cv2.FONT_HERSHEY_SIMPLEX, max(0.35, width / 1600),
                (255, 255, 255), 1, cv2.LINE_AA)
    atomic_write_image(path, image)


# -- checking a data set ----------------------------------------------------------------

def check_dataset(root: Path) -> list[Problem]:
    """Everything wrong with a data set folder: the CSV's own checks
    (rig/labels.py), then files missing or of the wrong size, masks missing
    for simulated rows, offset rows without their centred partner, and objects
    on both sides of a split."""
    csv_path = Path(root) / "labels.csv"
    rows = read_labels(csv_path)  # raises BadInput naming every bad line
    centred = {row.image: row for row in rows if not row.centred_image}
    problems: list[Problem] = []
    for line, row in enumerate(rows, start=2):
        problems += _file_problems(csv_path, line, row)
        problems += _partner_problems(csv_path, line, row, centred)
    problems += _split_problems(csv_path, rows)
    return problems


def _file_problems(csv_path: Path, line: int, row: LabelRow) -> list[Problem]:
    wanted = [("image", row.image)]
    if row.source == "sim":
        wanted.append(("mask", Layout.mask_name(row.image)))
    found = []
    for kind, name in wanted:
        size = _image_size(resolve_image(csv_path, name))
        if size is None:
            found.append(Problem(str(csv_path), f"the {kind} file is missing or unreadable", line=line,
                                 key="image", value=name))
        elif size != (row.width, row.height):
            found.append(Problem(str(csv_path), f"the {kind} is {size[0]}×{size[1]}, the row says "
                                                f"{row.width}×{row.height}", line=line, key="image", value=name))
    return found


def _image_size(path: Path) -> tuple[int, int] | None:
    """Width and height from the file's header, without decoding it."""
    try:
        with Image.open(path) as image:
            return image.size
    except OSError:
        return None


def _partner_problems(csv_path: Path, line: int, row: LabelRow, centred: dict[str, LabelRow]) -> list[Problem]:
    if not row.centred_image:
        return []
    partner = centred.get(row.centred_image)
    if partner is None:
        return [Problem(str(csv_path), "an offset image with no centred partner in this CSV (its label was "
                                       "measured against an image the set does not hold)", line=line,
                        key="centred_image", value=row.centred_image)]
    clashes = [name for name in ("object_id", "scene_id", "subset", "zoom")
               if getattr(row, name) != getattr(partner, name)]
    return [Problem(str(csv_path), f"differs from its centred partner {partner.image} "
                                   f"({getattr(partner, name)!r}); offset images inherit it", line=line,
                    key=name, value=getattr(row, name)) for name in clashes]


def _split_problems(csv_path: Path, rows: list[LabelRow]) -> list[Problem]:
    """The split is at object level (SPEC §6): no object on two sides."""
    subsets: dict[str, set[str]] = defaultdict(set)
    for row in rows:
        subsets[row.object_id].add(row.subset)
    return [Problem(str(csv_path), f"object is in several subsets ({', '.join(sorted(sides))}); the split "
                                   f"must be at object level", key="object_id", value=object_id)
            for object_id, sides in sorted(subsets.items()) if len(sides) > 1]
