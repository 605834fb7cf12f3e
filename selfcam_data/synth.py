"""Synthetic data sets from the simulated rig, made by the capture protocol
itself (selfcam_data/collect.py): in each random scene the world's truth plays
the operator, centring every subject and picking its zoom, and the offset
images are labelled by SIFT against the centred image exactly as on a real
rig. The true offsets sit beside the SIFT labels, and the subject's saliency
mask beside each image. What is drawn, and from which seed, is the recipe
(selfcam_data/synth_recipe.py).

Folder (selfcam_data/layout.py, docs/datasets.md): ``recipe.json``,
``labels.csv``, ``images/``, ``masks/``, ``report.json``, and ``parts/`` (one
CSV per finished scene, so an interrupted run resumes where it stopped).
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import cv2
import numpy as np

from rig.calibration import geometry
from rig.clock import SimClock
from rig.files import atomic_write_text
from rig.gimbals.base import GimbalLimits, StepSize
from rig.offsets import OffsetEstimate
from rig.rig import Rig
from rig.sim import textures
from rig.sim.devices import SimCamera, SimGimbal, SimZoom
from rig.sim.world import View, World, WorldConfig
from selfcam_data.check import check_dataset
from selfcam_data.collect import (
    Centring,
    CollectSettings,
    Labeller,
    ObjectInfo,
    ObjectUnusable,
    OffsetBounds,
    SiftLabeller,
    collect_object,
)
from selfcam_data.labels import LabelRow, read_labels, rebase, write_labels
from selfcam_data.layout import LABELS_CSV, RECIPE_JSON, REPORT_JSON, Layout, part_paths
from selfcam_data.synth_recipe import ScenePlan, SynthRecipe, plan_scenes
from validation.problems import BadInput, Problem, bad_input

# A geared, micro-stepped head: centring is exact to a fraction of a pixel even
# with the longest lens, so the labels measure the labeller, not the motor steps.
FINE_STEPS = StepSize(0.001, 0.001)
LENS_RANGE = (0.4, 40.0)  # focal length in units of the image width (fisheye-ish .. telephoto)
MAX_EXTENT = 0.95  # a subject wider than this share of the frame at zoom 0 cannot be framed


def build_world(plan: ScenePlan, recipe: SynthRecipe) -> World:
    config = WorldConfig(
        rig_height_m=plan.rig_height_m,
        cluttered=plan.cluttered,
        clutter=plan.clutter,
        focal_px=plan.focal_widths * recipe.capture_width,
        reference_width=recipe.capture_width,
        kind=plan.world,
        plant_sources="train",  # the photo world's test-only sources are never trained on
    )
    if plan.roster:
        world = World.for_roster(list(plan.roster), plan.world_seed, config)
    else:
        world = World.random_scene(
            plan.world_seed,
            config,
            subjects=len(plan.zoom_targets),
            plant_share=recipe.plant_share,
            plants_only=plan.plants_only,
        )
    world.lighting = plan.lighting
    return world


def choose_lens(world: World, subject_id: str, day: int, zoom_target: int, size: tuple[int, int]) -> float:
    """Set the world's focal length so the centred subject's optimal zoom is
    about ``zoom_target``: its extent grows in proportion to the focal length,
    and the framing rule gives level n to extents near fill·(1 − (n + ½)/20).
    Returns the focal length (pixels of the capture width)."""
    pan, tilt = world.centring_pose(subject_id, day)
    truth = world.truth(View(pan, tilt, 0, *size), day, subject_id)
    extent = max(truth.extent)
    focal = world.config.focal_px
    if extent > 0:
        wanted = world.config.fill * (1 - (zoom_target + 0.5) / 20)
        low, high = (bound * world.config.reference_width for bound in LENS_RANGE)
        focal = min(max(focal * wanted / extent, low), high)
    # A zoom lens on the same bench: the world reads its focal length from the config on every view.
    world.config = replace(world.config, focal_px=float(focal))
    return float(focal)


class SimOperator:
    """The world's truth plays the operator: it centres a subject exactly (to
    the gimbal's step) and picks the zoom level the framing rule gives."""

    def __init__(self, world: World, day: int):
        self.world, self.day = world, day

    def centre(self, rig: Rig, object_id: str) -> Centring:
        pan, tilt = self.world.centring_pose(object_id, self.day)
        if not rig.gimbal.limits.contains(pan, tilt):
            raise ObjectUnusable(f"centring needs pan {pan:+.2f}°, tilt {tilt:+.2f}°, outside the gimbal's limits")
        pose = rig.move_to(pan, tilt, 0)
        width, height = rig.camera.resolution
        truth = self.world.truth(View(pose.pan, pose.tilt, 0, width, height), self.day, object_id)
        if max(truth.extent) > MAX_EXTENT:
            raise ObjectUnusable(f"it spans {max(truth.extent):.0%} of the frame at zoom 0: no crop frames it")
        return Centring(pose.pan, pose.tilt, truth.optimal_zoom)

    def rotate(self, object_id: str, angle: int, angles: int) -> None:
        self.world.subject(object_id).angle += 2 * math.pi / angles


class SimWitness:
    """The simulated camera's truth about one subject in its current view.

    The true offset is where the subject's centre appears: the point at the
    image centre when the rig is centred on the subject exactly (the world's
    centring pose, not the one the gimbal's steps allow), projected into the
    current view. It is the same quantity the SIFT label measures against the
    operator's centred image, so the two differ by the labeller's error plus
    what the operator left uncentred; moving by it centres the subject exactly.
    """

    def __init__(self, camera: SimCamera, subject_id: str):
        self.camera, self.subject_id = camera, subject_id
        self._centre_ray: tuple[float, np.ndarray] | None = None  # (subject angle, world direction)

    def offset(self) -> tuple[float, float]:
        view = self.camera.view()
        K = self.camera.world.camera_matrix(view)
        point = self.camera.world.centre + self._subject_direction()
        u, v = geometry.project(K, view.pan, view.tilt, self.camera.world.centre, point[None])[0]
        if np.isnan(u):
            return math.inf, math.inf  # behind the camera
        return float((u - view.width / 2) / (view.width / 2)), float(-(v - view.height / 2) / (view.height / 2))

    def _subject_direction(self) -> np.ndarray:
        """The optical axis of the exact centring pose; found again once the object is turned."""
        world, angle = self.camera.world, self.camera.world.subject(self.subject_id).angle
        if self._centre_ray is None or self._centre_ray[0] != angle:
            pan, tilt = world.centring_pose(self.subject_id, self.camera.day)
            self._centre_ray = (angle, geometry.camera_to_world(pan, tilt)[:, 2])
        return self._centre_ray[1]

    def mask(self) -> np.ndarray:
        return self.camera.world.saliency_mask(self.camera.view(), self.camera.day, [self.subject_id])


def nearer_plant(world: World, view: View, day: int, subject_id: str) -> str:
    """Another plant whose centre is inside ``view`` and nearer the image
    centre than the subject's, or "" (a policy framing this view would go
    for that plant, so the frame must not be labelled about this one)."""
    own = world.truth(view, day, subject_id)
    distance = math.hypot(own.dx, own.dy)
    for other in world.subjects():
        if other.id == subject_id or not other.is_plant:
            continue
        truth = world.truth(view, day, other.id)
        if truth.in_view and math.hypot(truth.dx, truth.dy) < distance:
            return other.id
    return ""


class NearestPlantLabeller:
    """SIFT labels only for frames whose plant is the one nearest the centre."""

    def __init__(self, camera: SimCamera, subject_id: str, labeller: Labeller | None = None):
        self.camera, self.subject_id = camera, subject_id
        self.labeller = labeller or SiftLabeller()

    def __call__(self, centred: np.ndarray, offset: np.ndarray) -> OffsetEstimate:
        # The truth is checked first: it costs far less than matching.
        rival = nearer_plant(self.camera.world, self.camera.view(), self.camera.day, self.subject_id)
        if not rival:
            return self.labeller(centred, offset)
        height, width = offset.shape[:2]
        reason = f"plant {rival} is nearer the image centre than {self.subject_id}"
        return OffsetEstimate(math.nan, math.nan, math.nan, math.nan, 0, 0, False, reason, width, height)


def jpeg_artefacts(quality: int) -> Callable[[np.ndarray], np.ndarray] | None:
    """Round-trip through JPEG at ``quality`` (0 = leave the image alone)."""
    if not quality:
        return None

    def finish(image: np.ndarray) -> np.ndarray:
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        return cv2.imdecode(encoded, cv2.IMREAD_COLOR) if ok else image

    return finish


# -- making scenes ------------------------------------------------------------------------


@dataclass
class SceneSummary:
    scene_id: str
    images: int = 0
    wanted: int = 0
    failed_attempts: int = 0
    seconds: float = 0.0  # wall time (includes waiting for a core on a busy machine)
    cpu_seconds: float = 0.0  # this process's CPU time for the scene
    problems: list[str] = field(default_factory=list)
    error: str = ""  # a crash making the scene (a bug): its traceback


def make_scene(
    plan: ScenePlan, recipe: SynthRecipe, root: Path, on_image: Callable[[], None] = lambda: None
) -> SceneSummary:
    """Capture every subject of one scene and write its part files."""
    started, cpu_started = time.perf_counter(), time.process_time()
    # FLANN's k-d trees draw from OpenCV's global RNG: seeded per scene, a scene's
    # labels do not depend on what the process matched before (worker count, order).
    cv2.setRNGSeed(plan.world_seed % 2**31)
    world = build_world(plan, recipe)
    size = (recipe.capture_width, recipe.capture_height)
    clock = SimClock()
    gimbal, zoom = SimGimbal(clock, GimbalLimits(), FINE_STEPS), SimZoom()
    camera = SimCamera(world, gimbal, zoom, clock, *size, day=plan.day, seed=plan.world_seed)
    rig = Rig(camera, gimbal, zoom, clock)
    layout = Layout(root, (recipe.width, recipe.height), finish=jpeg_artefacts(plan.jpeg_quality))
    settings = CollectSettings(recipe.offsets, recipe.angles, recipe.attempts, OffsetBounds(reach=recipe.reach))
    operator = SimOperator(world, plan.day)
    summary, rows = SceneSummary(plan.scene_id), []
    subjects = world.subjects()
    assert len(subjects) == plan.subject_count, "the world made another number of subjects than planned"
    # A roster's bench keeps its one lens; elsewhere each subject gets the lens its zoom target needs.
    targets: tuple[int | None, ...] = (None,) * len(subjects) if plan.roster else plan.zoom_targets
    for k, (subject, target, subset) in enumerate(zip(subjects, targets, plan.subsets)):
        if target is not None:
            choose_lens(world, subject.id, plan.day, target, size)
        info = ObjectInfo(subject.id, plan.scene_id, subset, subject.is_plant, "sim")
        result = collect_object(
            rig,
            operator,
            info,
            settings,
            layout,
            np.random.default_rng([plan.world_seed, k]),
            labeller=NearestPlantLabeller(camera, subject.id) if plan.plants_only else None,
            camera_matrix=world.camera_matrix(View(0.0, 0.0, 0, *size)),
            witness=SimWitness(camera, subject.id),
            on_image=on_image,
        )
        rows += result.rows
        summary.wanted += result.wanted
        summary.failed_attempts += result.failed_attempts
        summary.problems += [str(p) for p in result.problems]
    summary.images, summary.seconds = len(rows), time.perf_counter() - started
    summary.cpu_seconds = time.process_time() - cpu_started
    _write_part(root, summary, rows)
    return summary


def _write_part(root: Path, summary: SceneSummary, rows: list[LabelRow]) -> None:
    csv_path, json_path = part_paths(root, summary.scene_id)
    atomic_write_text(json_path, json.dumps(asdict(summary), indent=1, ensure_ascii=False))
    write_labels(csv_path, rebase(rows, root / LABELS_CSV, csv_path))


def _read_summary(root: Path, scene_id: str) -> SceneSummary:
    return SceneSummary(**json.loads(part_paths(root, scene_id)[1].read_text()))


def _read_rows(root: Path, scene_id: str) -> list[LabelRow]:
    csv_path = part_paths(root, scene_id)[0]
    return rebase(read_labels(csv_path), csv_path, root / LABELS_CSV)


def _scene_job(job: tuple[ScenePlan, SynthRecipe, Path]) -> SceneSummary:
    """A worker's scene; a crash is returned with its traceback so the others go on."""
    plan, recipe, root = job
    try:
        return make_scene(plan, recipe, root)
    except Exception:  # noqa: BLE001 - reported per scene, the run goes on and exits 1
        return SceneSummary(plan.scene_id, error=traceback.format_exc())


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one core per worker: --workers is the CPU the run takes


@contextlib.contextmanager
def _single_threaded_opencv() -> Iterator[None]:
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(previous)


# -- the whole set ------------------------------------------------------------------------


@dataclass
class SynthReport:
    recipe: SynthRecipe
    scenes: list[SceneSummary]
    seconds: float  # wall time of this run
    made_now: int  # images made by this run (not by an earlier, resumed one)
    cpu_seconds: float = 0.0  # the CPU time the scenes of this run took, in all workers
    problems: list[Problem] = field(default_factory=list)  # of the finished set (should be none)

    @property
    def images(self) -> int:
        return sum(s.images for s in self.scenes)

    @property
    def failed(self) -> list[SceneSummary]:
        return [s for s in self.scenes if s.error]

    @property
    def images_per_second(self) -> float:
        return self.made_now / self.seconds if self.seconds > 0 else 0.0

    @property
    def cpu_seconds_per_image(self) -> float:
        """CPU time per image this run made: what an image costs on a free core,
        whatever else the machine was doing."""
        return self.cpu_seconds / self.made_now if self.made_now else 0.0


def synthesise(
    recipe: SynthRecipe, root: Path, workers: int = 2, progress: Callable[[int, int], None] = lambda done, total: None
) -> SynthReport:
    """Make (or finish making) the data set in ``root``. ``progress(done, total)``
    counts planned images of finished scenes, called as each scene finishes."""
    root = Path(root)
    _claim_folder(recipe, root)
    plans = plan_scenes(recipe)
    planned = {p.scene_id: recipe.per_object * p.subject_count for p in plans}
    done = {p.scene_id: _read_summary(root, p.scene_id) for p in plans if part_paths(root, p.scene_id)[0].exists()}
    todo = [p for p in plans if p.scene_id not in done]
    finished = sum(planned[scene_id] for scene_id in done)
    progress(finished, sum(planned.values()))
    started, made_now, cpu_seconds = time.perf_counter(), 0, 0.0
    for summary in _run_scenes(todo, recipe, root, workers):
        done[summary.scene_id] = summary
        made_now += summary.images
        cpu_seconds += summary.cpu_seconds
        finished += planned[summary.scene_id]
        progress(finished, sum(planned.values()))
    report = SynthReport(
        recipe, [done[p.scene_id] for p in plans], time.perf_counter() - started, made_now, cpu_seconds
    )
    _assemble(root, report)
    return report


def _claim_folder(recipe: SynthRecipe, root: Path) -> None:
    """Write recipe.json, or check that the folder was started with the same recipe."""
    recipe_path = root / RECIPE_JSON
    if recipe_path.exists():
        try:
            existing = SynthRecipe.from_json(json.loads(recipe_path.read_text()), str(recipe_path))
        except json.JSONDecodeError as error:
            raise bad_input(recipe_path, f"is not JSON ({error}); remove the folder or use another --out") from None
        if existing != recipe:
            changed = [f.name for f in fields(SynthRecipe) if getattr(existing, f.name) != getattr(recipe, f.name)]
            raise bad_input(
                recipe_path,
                f"this folder holds a set made with other settings ({', '.join(changed)}); "
                f"use another --out, or the same settings to resume it",
            )
    elif root.exists() and any(root.iterdir()):
        raise bad_input(root, "exists and is not a synth data set (no recipe.json); use an empty or new folder")
    else:
        atomic_write_text(recipe_path, json.dumps(recipe.to_json(), indent=1) + "\n")


def _run_scenes(plans: list[ScenePlan], recipe: SynthRecipe, root: Path, workers: int) -> Iterator[SceneSummary]:
    jobs = [(plan, recipe, root) for plan in plans]
    if workers <= 1 or len(jobs) <= 1:
        with _single_threaded_opencv():
            yield from map(_scene_job, jobs)
        return
    # spawn: workers start clean (no inherited OpenCV thread pools or caches).
    with multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
        yield from pool.imap_unordered(_scene_job, jobs)


def _assemble(root: Path, report: SynthReport) -> None:
    """labels.csv from every finished scene (in plan order), checked; then report.json."""
    rows: list[LabelRow] = []
    for summary in report.scenes:
        if not summary.error:
            rows += _read_rows(root, summary.scene_id)
    write_labels(root / LABELS_CSV, rows)
    try:
        report.problems = check_dataset(root)
    except BadInput as error:
        report.problems = error.problems
    atomic_write_text(root / REPORT_JSON, json.dumps(report_json(report, rows), indent=1, ensure_ascii=False) + "\n")


def report_json(report: SynthReport, rows: list[LabelRow]) -> dict:
    offsets = [r for r in rows if r.centred_image]
    error_px = [math.hypot(r.x_px - r.true_dx * r.width / 2, r.y_px - r.true_dy * r.height / 2) for r in offsets]
    return {
        "recipe": report.recipe.to_json(),
        "complete": not report.failed and not report.problems,
        "images": report.images,
        "planned": sum(s.wanted for s in report.scenes),
        "scenes": len(report.scenes),
        "failed_scenes": {s.scene_id: s.error for s in report.failed},
        "objects": len({r.object_id for r in rows}),
        "subsets": dict(Counter(r.subset for r in rows)),
        "objects_per_subset": dict(Counter(subset for _, subset in {(r.object_id, r.subset) for r in rows})),
        "plants": sum(r.is_plant for r in rows),
        "zoom_levels": dict(sorted(Counter(r.zoom for r in rows).items())),
        "failed_attempts": sum(s.failed_attempts for s in report.scenes),
        "label_error_px": {
            "median": float(np.median(error_px)) if error_px else None,
            "p95": float(np.percentile(error_px, 95)) if error_px else None,
            "note": "SIFT label against the world's truth, in pixels of the stored images",
        },
        # Without ../shared/data the "photo" plants are drawn as rosettes: the same recipe gives other images.
        "arabidopsis_photos": len(textures.arabidopsis_series()),
        "this_run": {
            "seconds": round(report.seconds, 1),
            "images": report.made_now,
            "images_per_second": round(report.images_per_second, 3),
            "cpu_seconds_per_image": round(report.cpu_seconds_per_image, 4),
        },
        "set_problems": [str(p) for p in report.problems],
        "capture_problems": [p for s in report.scenes for p in s.problems],
    }
