"""The capture protocol (thesis 3.1): an operator centres an object and picks
the zoom that frames it; the rig then visits random offsets around the centred
pose, captures each, labels it against the centred image (rig/offsets.py) and
makes one labels-CSV row per image (docs/conventions.md, Labels CSV;
selfcam_data/labels.py). Halfway the operator turns the object round and the
process repeats (two angles per object).

Who the operator is does not matter here: a person at the terminal
(``selfcam_data.collect_ui.TerminalOperator``: jog keys, a live preview image
file) or, on the simulated rig, the world's truth (selfcam_data/synth.py), so
this module needs no terminal. Captures are made at zoom level 0, as on the
thesis rig, whose lens was fixed; the zoom column is the level the operator
chose for the centred image, inherited by its offset images (thesis 3.1.1;
training applies it only near the centre).

Nothing is dropped silently and no label is made up: an offset whose label
cannot be measured is reported and a new offset is tried in its place. Where
the files go is selfcam_data/layout.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from rig.gimbals.base import GimbalLimits
from rig.offsets import Features, OffsetEstimate, OffsetSettings, detect_features, estimate_from_matches, match_features
from rig.rig import Pose, Rig
from selfcam_data.labels import LabelRow
from selfcam_data.layout import Layout, image_name
from validation.problems import Problem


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
        """Where the subject's centre truly is in the current view, as (dx, dy)
        (docs/conventions.md, Offsets)."""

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

    def resolve(
        self, camera_matrix: np.ndarray | None, width: int, height: int, centred_tilt: float
    ) -> tuple[float, float]:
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


def collect_object(
    rig: Rig,
    operator: Operator,
    info: ObjectInfo,
    settings: CollectSettings,
    layout: Layout,
    rng: np.random.Generator,
    *,
    labeller: Labeller | None = None,
    camera_matrix: np.ndarray | None = None,
    witness: Witness | None = None,
    on_image: Callable[[], None] = lambda: None,
) -> ObjectResult:
    """Capture and label one object at every angle; the images are written as
    they are taken, the rows are returned (the caller writes the CSV)."""
    session = _Session(
        rig,
        operator,
        info,
        settings,
        layout,
        rng,
        labeller or SiftLabeller(),
        camera_matrix,
        witness,
        on_image,
        ObjectResult(wanted=settings.angles * (settings.offsets + 1)),
    )
    for angle in range(settings.angles):
        if angle:
            operator.rotate(info.object_id, angle, settings.angles)
        try:
            centring = operator.centre(rig, info.object_id)
        except ObjectUnusable as error:
            session.result.problems.append(
                Problem(info.object_id, f"angle {angle}: not collected: {error}", item=info.scene_id)
            )
            continue
        _collect_angle(session, angle, centring)
    return session.result


def _collect_angle(session: _Session, angle: int, centring: Centring) -> None:
    rig, settings = session.rig, session.settings
    pose = rig.move_to(centring.pan, centring.tilt, 0)
    centred = rig.frame()
    centred_name = image_name(session.info.scene_id, session.info.object_id, angle, 0)
    _store(session, centred_name, centred, (0.0, 0.0), centring.zoom)
    bounds = settings.bounds.resolve(session.camera_matrix, centred.shape[1], centred.shape[0], pose.tilt)
    for k in range(1, settings.offsets + 1):
        name = image_name(session.info.scene_id, session.info.object_id, angle, k)
        if not _collect_offset(session, name, centred, centred_name, pose, bounds, centring.zoom):
            # So many misses in a row say the view itself gives SIFT too little to match.
            session.result.problems.append(
                Problem(
                    name,
                    f"angle {angle} stopped with {k - 1} of {settings.offsets} offset images: none of "
                    f"{settings.attempts} offsets in a row could be labelled (see the problems above)",
                    item=session.info.object_id,
                )
            )
            break
    rig.move_to(pose.pan, pose.tilt, 0)  # back to the centre, ready for the object to be turned


def _collect_offset(
    session: _Session,
    name: str,
    centred: np.ndarray,
    centred_name: str,
    pose: Pose,
    bounds: tuple[float, float],
    zoom: int,
) -> bool:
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
        session.result.problems.append(
            Problem(
                name,
                f"attempt {attempt} at pan {reached.pan:+.3f}°, tilt {reached.tilt:+.3f}° "
                f"(centred at {pose.pan:+.3f}°, {pose.tilt:+.3f}°): no label: {reason}",
                item=session.info.object_id,
            )
        )
    return False


def _random_offset(
    rng: np.random.Generator, pose: Pose, bounds: tuple[float, float], limits: GimbalLimits
) -> tuple[float, float]:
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


def _store(
    session: _Session,
    name: str,
    frame: np.ndarray,
    offset: tuple[float, float],
    zoom: int,
    centred_name: str = "",
    estimate: OffsetEstimate | None = None,
) -> None:
    """Write the image (and, when simulated, its mask) and make its row."""
    layout, info = session.layout, session.info
    width, height = layout.size_of(frame)
    truth = session.witness.offset() if session.witness else (None, None)
    layout.save_image(name, frame)
    if session.witness:
        layout.save_mask(name, session.witness.mask())
    session.result.rows.append(
        LabelRow.from_pixels(
            image=name,
            object_id=info.object_id,
            scene_id=info.scene_id,
            subset=info.subset,
            is_plant=info.is_plant,
            x_px=offset[0] * width / 2,
            y_px=offset[1] * height / 2,
            width=width,
            height=height,
            zoom=zoom,
            source=info.source,
            true_dx=truth[0],
            true_dy=truth[1],
            centred_image=centred_name,
            matches=estimate.matches if estimate else None,
            inliers=estimate.inliers if estimate else None,
        )
    )
    session.on_image()
