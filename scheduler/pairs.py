"""Keeping the night's move frames as labelled training pairs (docs/flywheel.md,
Keeping pairs).

On its way to each plant the rig sees a few frames before the policy says
centred; each of them, against the converged frame, is a labelled pair as the
thesis collected them (a centred image and an offset image of one scene). During
the night a ``PairKeeper`` downsizes every frame a policy saw and writes it, on
a thread of its own so that the night never waits for the disk:

    <captures>/pairs/<night ISO>/<plant_id>/step-<k>.jpg   k counts the plant's frames
    <captures>/pairs/<night ISO>/<plant_id>/steps.json     their poses and policy, the converged step

A plant that did not converge (or failed) keeps nothing. After the night,
``label_night`` labels each kept frame against its plant's converged frame with
the SIFT labeller (rig/offsets.py) and writes beside the plants:

    labels.csv       the labels CSV (docs/conventions.md, Labels CSV)
    provenance.csv   each row's poses, policy, model and run
    summary.json     pairs kept, rejected by reason, the label error against the truth (simulated rigs)

The pairs folder is held under ``[flywheel] pairs_max_mb``: the oldest nights
go first, never the current one. Keeping never fails or changes a night: a disk
error stops keeping for the night with a warning.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as dt
import io
import json
import logging
import math
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.calibration import geometry
from rig.calibration.model import Calibration
from rig.files import atomic_write_bytes, atomic_write_text
from rig.offsets import Features, OffsetEstimate, OffsetSettings, detect_features, estimate_from_matches, match_features
from rig.rig import Pose
from scheduler.growth import MIN_EXG, normalise
from scheduler.night import PlantResult
from scheduler.rigs import site_calibration
from scheduler.roster import Plant
from scheduler.site import Site
from selfcam_data.autolabel import ImageError, load_image
from selfcam_data.labels import LabelRow, write_labels
from selfcam_jax.classical import ClassicalConfig, find_subject, vegetation_mask
from selfcam_jax.policy import Policy

log = logging.getLogger("selfcam.pairs")

PAIRS_FOLDER = "pairs"
STEPS_JSON = "steps.json"
LABELS_CSV = "labels.csv"
PROVENANCE_CSV = "provenance.csv"
SUMMARY_JSON = "summary.json"
JPEG_QUALITY = 95
PROVENANCE_COLUMNS = (
    "image",
    "night",
    "plant_id",
    "step",
    "pan",
    "tilt",
    "zoom",
    "converged_pan",
    "converged_tilt",
    "converged_zoom",
    "policy",
    "model_id",
    "run",
)
# Why a kept frame got no label (the summary counts each).
NO_LABEL = "no_label"  # the SIFT estimate failed its checks
CUT_BY_FRAME = "cut_by_frame"  # the plant touches the offset frame's edge: its centre is not where it looks
ZOOMED_PAST = "zoomed_past"  # taken nearer than the converged view: the label's zoom would be negative
UNREADABLE = "unreadable"  # the kept JPEG cannot be read back
OFF_THE_PLANT = "converged_off_the_plant"  # the converged frame has no whole plant at its centre
# A converged frame is a partner only when the vegetation analysis finds a
# plant this near its centre (normalised): a policy that "converged" on a pot, a
# label or empty bench would otherwise teach the model its own mistake.
CENTRED_PLANT_WITHIN = 0.15
TRUTH_OUTSIDE = "truth_outside"  # simulated rigs: the label lies in the frame, the truth does not (an edge case)


def night_folder(captures: str | Path, night: dt.date) -> Path:
    return Path(captures) / PAIRS_FOLDER / night.isoformat()


def night_label_files(captures: str | Path) -> list[Path]:
    """Every night's labels CSV under a captures folder, oldest night first."""
    return sorted((Path(captures) / PAIRS_FOLDER).glob(f"*/{LABELS_CSV}"))


def frame_name(step: int) -> str:
    return f"step-{step}.jpg"


def downsize(frame: np.ndarray, width: int) -> np.ndarray:
    """The frame at ``width`` pixels wide, its aspect kept (never enlarged)."""
    height, old_width = frame.shape[:2]
    if old_width <= width:
        return frame
    size = (width, max(1, round(height * width / old_width)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def encode_jpeg(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} frame as JPEG")
    return encoded.tobytes()


# -- keeping, during the night ---------------------------------------------------------


@dataclass(frozen=True)
class KeptFrame:
    step: int
    pan: float
    tilt: float
    zoom: int
    policy: str
    model_id: str


def folder_bytes(folder: Path) -> int:
    total = 0
    for root, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except FileNotFoundError:
                continue
    return total


class DiskBound:
    """The pairs folder's size against its bound: room is made by dropping
    the oldest other nights' folders; the current night's is never dropped."""

    def __init__(self, root: Path, current: str, max_bytes: int):
        self.root, self.current_name, self.max_bytes = root, current, max_bytes
        self.older: list[tuple[Path, int]] = []  # (folder, bytes) of the other nights, oldest first
        self.current = 0  # bytes in the current night's folder

    def measure(self) -> None:
        root = self.root
        nights = sorted(p for p in root.glob("*") if p.is_dir() and _is_night(p.name)) if root.is_dir() else []
        self.older = [(p, folder_bytes(p)) for p in nights if p.name != self.current_name]
        self.current = folder_bytes(root / self.current_name)

    def used(self) -> int:
        return self.current + sum(size for _, size in self.older)

    def make_room(self, needed: int) -> bool:
        """Drop the oldest nights until ``needed`` more bytes fit; False when
        even the current night alone leaves no room for them."""
        while self.used() + needed > self.max_bytes and self.older:
            folder, size = self.older.pop(0)
            shutil.rmtree(folder)
            log.info("pairs: dropped %s (%.1f MB) to stay under pairs_max_mb", folder.name, size / 1e6)
        return self.used() + needed <= self.max_bytes


def _is_night(name: str) -> bool:
    try:
        dt.date.fromisoformat(name)
    except ValueError:
        return False
    return True


class PairKeeper:
    """Keeps one night's move frames. The night's thread only hands each frame
    over (a frame is never written to once taken: the policy and the saved
    image only read it); downsizing, encoding, writing and deleting run in
    order on one worker thread. ``close`` waits for them."""

    def __init__(self, captures: Path, night: dt.date, width: int, max_bytes: int, run_id: str = ""):
        self.folder = night_folder(captures, night)
        self.night, self.width, self.run_id = night, width, run_id
        self.stopped = ""  # why keeping stopped for the night, or ""
        self._frames: dict[str, list[KeptFrame]] = {}
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pairs")
        self._bound = DiskBound(self.folder.parent, self.folder.name, max_bytes)
        self._keeping = ""  # the plant whose frames the worker is writing
        self._submit(self._start)  # measuring the folder walks the disk: not on the night's thread

    def keep_frame(self, plant: Plant, pose: Pose, frame: np.ndarray, policy: Policy) -> None:
        """NightContext.keep_frame: one frame a policy saw at ``pose``."""
        if self.stopped:
            return
        frames = self._frames.setdefault(plant.id, [])
        kept = KeptFrame(len(frames), pose.pan, pose.tilt, pose.zoom, policy.name, policy.model_id)
        frames.append(kept)
        self._submit(self._write, plant.id, kept.step, frame)

    def plant_done(self, result: PlantResult) -> None:
        """The plant's result is known: keep its frames if it converged, else drop them."""
        frames = self._frames.pop(result.plant.id, [])
        if frames:
            self._submit(self._finish, result, frames)

    def close(self) -> None:
        """Wait for the writes; a plant the night left without a result (it
        stopped on it) keeps nothing."""
        for plant_id in self._frames:
            self._submit(self._drop, plant_id)
        self._worker.shutdown(wait=True)

    def _submit(self, job, *args) -> None:
        if not self.stopped:
            self._worker.submit(self._guarded, job, *args)

    def _guarded(self, job, *args) -> None:
        if self.stopped:
            return
        try:
            job(*args)
        except (OSError, ValueError) as error:  # the night goes on without its pairs
            self._stop(f"{type(error).__name__}: {error}")
            with contextlib.suppress(OSError):  # the plant being kept would stay half kept
                self._drop(self._keeping)

    def _stop(self, why: str) -> None:
        self.stopped = why
        log.warning("pairs: stopped keeping for night %s: %s", self.night, why)

    def _start(self) -> None:
        self._bound.measure()
        if not self._bound.make_room(0):
            self._stop(f"this night's pairs alone exceed pairs_max_mb ({self._bound.max_bytes / 1e6:.0f} MB)")

    def _write(self, plant_id: str, step: int, frame: np.ndarray) -> None:
        self._keeping, folder = plant_id, self.folder / plant_id
        if step == 0 and folder.exists():  # the plant imaged again this night: its latest frames only
            self._bound.current -= folder_bytes(folder)
            shutil.rmtree(folder)
        data = encode_jpeg(downsize(frame, self.width))
        if not self._bound.make_room(len(data)):
            self._drop(plant_id)  # half a plant's frames make no pairs
            self._stop(f"this night's pairs reached pairs_max_mb ({self._bound.max_bytes / 1e6:.0f} MB)")
            return
        atomic_write_bytes(folder / frame_name(step), data)
        self._bound.current += len(data)

    def _finish(self, result: PlantResult, frames: list[KeptFrame]) -> None:
        if result.status == "converged" and result.pose is not None:
            self._keep(result, result.pose, frames)
        else:
            self._drop(result.plant.id)
        self._keeping = ""

    def _keep(self, result: PlantResult, pose: Pose, frames: list[KeptFrame]) -> None:
        """The plant's frames become pairs: its steps.json records them and
        which is the converged one."""
        record = {
            "plant_id": result.plant.id,
            "night": self.night.isoformat(),
            "run": self.run_id,
            "converged_step": frames[-1].step,  # a converged run ends on its converged frame
            "converged": {"pan": pose.pan, "tilt": pose.tilt, "zoom": pose.zoom},
            "frames": [asdict(frame) for frame in frames],
        }
        text = json.dumps(record, indent=1) + "\n"
        atomic_write_text(self.folder / result.plant.id / STEPS_JSON, text)
        self._bound.current += len(text)

    def _drop(self, plant_id: str) -> None:
        folder = self.folder / plant_id
        if plant_id and folder.exists():
            self._bound.current -= folder_bytes(folder)
            shutil.rmtree(folder)


# -- labelling, after the night ----------------------------------------------------------


@dataclass
class NightLabels:
    rows: list[LabelRow]
    provenance: list[dict]
    rejections: list[dict]  # image, reason, detail
    errors_px: list[float]  # SIFT label against the truth, per labelled offset frame
    plants: list[str]  # plants with at least one labelled pair


def label_site_night(site: Site, captures: str | Path, night: dt.date) -> dict:
    """Label a night's kept pairs for a site (the truth too on a simulated rig); the summary."""
    truth = site_calibration(site) if site.is_simulated else None
    return label_night(night_folder(captures, night), truth)


def label_night(folder: Path, truth: Calibration | None = None, settings: OffsetSettings = OffsetSettings()) -> dict:
    """Label every converged plant's kept frames in a night's pairs folder and
    write labels.csv, provenance.csv and summary.json beside them. ``truth``: the
    ideal calibration of a simulated rig, to add ``true_dx, true_dy``. Returns the summary."""
    labels = NightLabels([], [], [], [], [])
    plants = sorted(p.parent for p in folder.glob(f"*/{STEPS_JSON}")) if folder.is_dir() else []
    for plant_folder in plants:
        _label_plant(plant_folder, json.loads((plant_folder / STEPS_JSON).read_text()), truth, settings, labels)
    summary = pairs_summary(folder.name, labels, truth is not None)
    if folder.is_dir():
        write_labels(folder / LABELS_CSV, labels.rows)
        atomic_write_text(folder / PROVENANCE_CSV, _provenance_text(labels.provenance))
        atomic_write_text(folder / SUMMARY_JSON, json.dumps(summary, indent=1) + "\n")
    return summary


def read_summary(captures: str | Path, night: dt.date) -> dict:
    """A labelled night's summary.json."""
    return json.loads((night_folder(captures, night) / SUMMARY_JSON).read_text())


def _label_plant(
    folder: Path, record: dict, truth: Calibration | None, settings: OffsetSettings, labels: NightLabels
) -> None:
    """The converged frame's features are found once and matched to each other frame."""
    converged = record["converged"]
    by_step = {frame["step"]: frame for frame in record["frames"]}
    centred_name = f"{folder.name}/{frame_name(record['converged_step'])}"
    try:
        centred = load_image(folder / frame_name(record["converged_step"]))
    except ImageError as error:
        labels.rejections.append(_rejected(centred_name, UNREADABLE, str(error)))
        return
    problem = off_the_plant(centred)
    if problem:
        for frame in record["frames"]:
            labels.rejections.append(_rejected(f"{folder.name}/{frame_name(frame['step'])}", OFF_THE_PLANT, problem))
        return
    features = detect_features(centred, settings, centred_name)
    centred_truth = (0.0, 0.0) if truth is not None else (None, None)
    centred_row = _row(record, centred_name, (0.0, 0.0), features.size, 0, true_d=centred_truth)
    rows = []
    for step, frame in sorted(by_step.items()):
        if step == record["converged_step"]:
            continue
        outcome = _label_frame(folder, frame, record, features, truth, settings)
        if isinstance(outcome, dict):
            labels.rejections.append(outcome)
            continue
        rows.append((outcome[0], frame))
        if outcome[1] is not None:
            labels.errors_px.append(outcome[1])
    if not rows:
        return
    labels.plants.append(record["plant_id"])
    for row, frame in [(centred_row, by_step[record["converged_step"]]), *rows]:
        labels.rows.append(row)
        labels.provenance.append(_provenance(row.image, record, frame, converged))


def _label_frame(
    folder: Path, frame: dict, record: dict, centred: Features, truth: Calibration | None, settings: OffsetSettings
) -> tuple[LabelRow, float | None] | dict:
    """The frame's label row and its error against the truth (px), or its rejection."""
    name = f"{folder.name}/{frame_name(frame['step'])}"
    converged_zoom = record["converged"]["zoom"]
    if frame["zoom"] > converged_zoom:
        return _rejected(name, ZOOMED_PAST, f"zoom {frame['zoom']} is above the converged zoom {converged_zoom}")
    try:
        image = load_image(folder / frame_name(frame["step"]))
    except ImageError as error:
        return _rejected(name, UNREADABLE, str(error))
    offset = detect_features(image, settings, name)
    estimate = estimate_from_matches(match_features(centred, offset, settings), settings=settings)
    if not estimate.ok:
        return _rejected(name, NO_LABEL, estimate.reason)
    if plant_cut_by_frame(image, estimate.point):
        return _rejected(name, CUT_BY_FRAME, f"the plant at {estimate.point} touches the frame's edge")
    size = offset.size
    if truth is None:
        return _row(record, name, (estimate.x_px, estimate.y_px), size, converged_zoom - frame["zoom"], estimate), None
    true_x, true_y = true_offset_px(truth, size, frame, record["converged"])
    if abs(true_x) > size[0] / 2 or abs(true_y) > size[1] / 2:
        return _rejected(name, TRUTH_OUTSIDE, f"the truth lies at ({true_x:+.1f}, {true_y:+.1f}) px, off the frame")
    true_d = (true_x / (size[0] / 2), true_y / (size[1] / 2))
    row = _row(record, name, (estimate.x_px, estimate.y_px), size, converged_zoom - frame["zoom"], estimate, true_d)
    return row, math.hypot(estimate.x_px - true_x, estimate.y_px - true_y)


def _rejected(image: str, reason: str, detail: str) -> dict:
    return {"image": image, "reason": reason, "detail": detail}


def _row(
    record: dict,
    image: str,
    offset_px: tuple[float, float],
    size: tuple[int, int],
    zoom: int,
    estimate: OffsetEstimate | None = None,
    true_d: tuple[float | None, float | None] = (None, None),
) -> LabelRow:
    """A label row; without an estimate, the converged frame's own (x = y = 0, its partner none)."""
    # Roster ids ([A-Za-z0-9-]+, docs/roster.md) already fit the labels CSV's id pattern; a night's ISO date too.
    return LabelRow.from_pixels(
        image=image,
        object_id=record["plant_id"],
        scene_id=record["night"],
        subset="train",
        is_plant=True,
        x_px=offset_px[0],
        y_px=offset_px[1],
        width=size[0],
        height=size[1],
        zoom=zoom,
        source="rig",
        true_dx=true_d[0],
        true_dy=true_d[1],
        centred_image=f"{record['plant_id']}/{frame_name(record['converged_step'])}" if estimate else "",
        matches=estimate.matches if estimate else None,
        inliers=estimate.inliers if estimate else None,
    )


def off_the_plant(converged_bgr: np.ndarray) -> str:
    """Why a converged frame cannot be trusted as centred on a plant, or "":
    the classical policy's plant finder sees no plant, or one off the centre.
    (Whether it is cut is not asked here: a framed plant's leaves may reach the
    edge of a downsized frame.)"""
    subject = find_subject(converged_bgr)
    if subject is None or subject.source != "vegetation":
        return "no plant found in the converged frame"
    if max(abs(subject.dx), abs(subject.dy)) > CENTRED_PLANT_WITHIN:
        return f"the plant nearest the converged frame's centre is at ({subject.dx:+.2f}, {subject.dy:+.2f})"
    return ""


def plant_cut_by_frame(image_bgr: np.ndarray, point: tuple[float, float]) -> bool:
    """Whether the plant at ``point`` (edge-based px) runs off the frame: the
    vegetation component (scheduler/growth.py's segmentation) holding the point,
    or nearest it, touches the image's edge. With no vegetation at all, nothing is cut."""
    mask = vegetation_mask(normalise(image_bgr), ClassicalConfig(min_exg=MIN_EXG))
    count, components, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return False
    ys, xs = np.nonzero(components)
    nearest = np.argmin((xs + 0.5 - point[0]) ** 2 + (ys + 0.5 - point[1]) ** 2)
    x0, y0, w, h = stats[components[ys[nearest], xs[nearest]], :4]
    height, width = mask.shape
    return bool(x0 == 0 or y0 == 0 or x0 + w == width or y0 + h == height)


def true_offset_px(
    calibration: Calibration, size: tuple[int, int], frame: dict, converged: dict
) -> tuple[float, float]:
    """Where the converged view's optical axis (its frame's centre) lands in a
    frame, in pixels from its centre (right and up positive): exact for a
    pan-tilt head that turns about the camera's centre through the ideal
    pinhole, as the simulator images."""
    width, height = size
    K_converged = calibration.camera_matrix(width, height, converged["zoom"])
    axis = geometry.camera_to_world(converged["pan"], converged["tilt"]) @ geometry.pixel_ray(
        K_converged, width / 2, height / 2
    )
    K = calibration.camera_matrix(width, height, frame["zoom"])
    u, v = geometry.project(K, frame["pan"], frame["tilt"], np.zeros(3), axis[None])[0]
    return float(u - width / 2), float(height / 2 - v)


def _provenance(image: str, record: dict, frame: dict, converged: dict) -> dict:
    return {
        "image": image,
        "night": record["night"],
        "plant_id": record["plant_id"],
        "step": frame["step"],
        "pan": frame["pan"],
        "tilt": frame["tilt"],
        "zoom": frame["zoom"],
        "converged_pan": converged["pan"],
        "converged_tilt": converged["tilt"],
        "converged_zoom": converged["zoom"],
        "policy": frame["policy"],
        "model_id": frame["model_id"],
        "run": record["run"],
    }


def _provenance_text(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, PROVENANCE_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def pairs_summary(night: str, labels: NightLabels, has_truth: bool) -> dict:
    """What a night's pairs came to: labelled pairs (offset frames with a
    label; the converged frames are their partners), rejections by reason, and
    on a simulated rig the labels' error against the truth in kept-frame pixels."""
    reasons: dict[str, int] = {}
    for rejection in labels.rejections:
        reasons[rejection["reason"]] = reasons.get(rejection["reason"], 0) + 1
    errors = np.asarray(labels.errors_px)
    return {
        "night": night,
        "pairs": len(labels.rows) - len(labels.plants),
        "rows": len(labels.rows),
        "plants_with_pairs": len(labels.plants),
        "plants": labels.plants,
        "rejected": reasons,
        "rejections": labels.rejections,
        "label_error_px": (
            {
                "count": int(errors.size),
                "median": float(np.median(errors)),
                "p90": float(np.percentile(errors, 90)),
                "max": float(errors.max()),
            }
            if has_truth and errors.size
            else None
        ),
    }
