"""Synthetic data sets from the simulated rig, made by the capture program itself
(rig/collect.py): in each random scene the world's truth plays the operator,
centring every subject and picking its zoom, and the offset images are
labelled by SIFT against the centred image exactly as on a real rig. The true
offsets sit beside the SIFT labels, and the subject's saliency mask beside
each image.

Randomised so that a model trained here has a chance on real photographs
(SPEC §8): plants and everyday objects, cluttered and plain scenes, camera
height, lens (chosen per object so the optimal zoom levels cover 0..16),
growth day, lighting, white balance, vignetting, blur, sensor noise and JPEG
artefacts. Every draw comes from the recipe's seed, so a recipe rebuilds its
set exactly.

The split is at object level (SPEC §6): whole scenes are held out as test,
the other scenes' objects are split train/val 75:25.

Folder (docs/datasets.md): ``recipe.json``, ``labels.csv``, ``images/``,
``masks/``, ``report.json``, and ``parts/`` (one CSV per finished scene, so an
interrupted run resumes where it stopped).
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

from rig import geometry
from rig.clock import SimClock
from rig.collect import (Centring, CollectSettings, Layout, ObjectInfo, ObjectUnusable, OffsetBounds,
                         check_dataset, collect_object)
from rig.files import atomic_write_text
from rig.gimbals.base import GimbalLimits, StepSize
from rig.labels import LabelRow, read_labels, rebase, write_labels
from rig.problems import BadInput, Problem, ProblemList, bad_input
from rig.rig import Rig
from rig.sim.devices import SimCamera, SimGimbal, SimZoom
from rig.sim import textures
from rig.sim.world import Lighting, View, World, WorldConfig
from rig.zoom import Z_MAX

GENERATOR_VERSION = 2  # bump when a change below makes a recipe give other images or labels
# 1: OpenCV's RNG was not reseeded per scene (sets rebuild exactly only with --workers 1).
# A geared, micro-stepped head: centring is exact to a fraction of a pixel even
# with the longest lens, so the labels measure the labeller, not the motor steps.
FINE_STEPS = StepSize(0.001, 0.001)
LENS_RANGE = (0.4, 40.0)  # focal length in units of the image width (fisheye-ish .. telephoto)
MAX_EXTENT = 0.95  # a subject wider than this share of the frame at zoom 0 cannot be framed


@dataclass(frozen=True)
class SynthRecipe:
    """Every setting that changes the data set (recipe.json)."""

    images: int = 1000  # at least this many images are planned (whole scenes)
    seed: int = 0
    width: int = 640  # images are stored at this size ...
    height: int = 360
    capture_width: int = 640  # ... after being rendered and labelled at this one
    capture_height: int = 360
    offsets: int = 12  # offset images per object and angle
    angles: int = 2
    attempts: int = 5
    reach: float = 0.9  # offsets put the centred point at most this far from the centre
    plain_share: float = 0.3  # uncluttered scenes (thesis 3.1.4.1)
    plant_share: float = 0.5
    test_share: float = 0.1  # of the scenes; 1 makes a held-out test set
    val_share: float = 0.25  # of the other scenes' objects
    max_subjects: int = 3
    max_day: int = 20
    generator: int = GENERATOR_VERSION

    @property
    def per_object(self) -> int:
        return self.angles * (self.offsets + 1)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: object, source: str) -> "SynthRecipe":
        if not isinstance(data, dict):
            raise bad_input(source, "a recipe is a JSON object of settings")
        known = {f.name for f in fields(cls)}
        problems = ProblemList(source)
        for key in sorted(set(data) - known):
            problems.add(f"unknown setting; allowed: {', '.join(sorted(known))}", key=key)
        for f in fields(cls):
            if f.name in data and type(data[f.name]) is not type(f.default) and \
                    not (isinstance(f.default, float) and type(data[f.name]) is int):
                problems.add(f"must be a {type(f.default).__name__}", key=f.name, value=data[f.name])
        problems.raise_if_any()
        recipe = cls(**{key: (float(v) if isinstance(getattr(cls, key), float) else v) for key, v in data.items()})
        recipe.check(source)
        return recipe

    def check(self, source: str = "command line") -> None:
        """Raise BadInput naming every setting out of range."""
        problems = ProblemList(source)
        key = (lambda name: "--" + name.replace("_", "-")) if source == "command line" else (lambda name: name)
        for name, low, high in (("images", 1, 10**7), ("width", 16, 8192), ("height", 16, 8192),
                                ("capture_width", 64, 8192), ("capture_height", 64, 8192), ("offsets", 0, 1000),
                                ("angles", 1, 36), ("attempts", 1, 100), ("max_subjects", 1, 8),
                                ("max_day", 0, 365)):
            if not low <= getattr(self, name) <= high:
                problems.add(f"must be {low}..{high}", key=key(name), value=getattr(self, name))
        for name, low, high in (("reach", 0.05, 1.0), ("plain_share", 0, 1), ("plant_share", 0, 1),
                                ("test_share", 0, 1), ("val_share", 0, 1)):
            if not low <= getattr(self, name) <= high:
                problems.add(f"must be in [{low:g}, {high:g}]", key=key(name), value=getattr(self, name))
        if min(self.width, self.height, self.capture_width, self.capture_height) > 0 and \
                abs(self.width / self.height - self.capture_width / self.capture_height) > 0.01:
            problems.add(f"the stored size must keep the capture's aspect ratio "
                         f"({self.capture_width}×{self.capture_height}); images are resized, not cropped",
                         key=key("width"), value=f"{self.width}×{self.height}")
        if self.generator != GENERATOR_VERSION:
            problems.add(f"this selfcam makes sets with generator {GENERATOR_VERSION}; an older recipe cannot be "
                         f"rebuilt exactly by it", key=key("generator"), value=self.generator)
        problems.raise_if_any()


@dataclass(frozen=True)
class ScenePlan:
    """One scene's draws: everything but what the world draws from its own seed."""

    index: int
    world_seed: int
    cluttered: bool
    clutter: int
    rig_height_m: float
    day: int
    lighting: Lighting
    jpeg_quality: int  # 0 = stored without JPEG artefacts
    zoom_targets: tuple[int, ...]  # per subject: the zoom level its lens is chosen for
    subsets: tuple[str, ...] = ()

    @property
    def scene_id(self) -> str:
        return f"w{self.world_seed}"


def plan_scenes(recipe: SynthRecipe) -> list[ScenePlan]:
    """Scenes until the planned images reach ``recipe.images``; scene i's draws
    depend only on (seed, i), so a larger set starts with the smaller one's scenes."""
    scenes: list[ScenePlan] = []
    planned = 0
    while planned < recipe.images:
        scenes.append(_draw_scene(recipe, len(scenes)))
        planned += recipe.per_object * len(scenes[-1].zoom_targets)
    return _assign_subsets(recipe, scenes)


def _draw_scene(recipe: SynthRecipe, index: int) -> ScenePlan:
    rng = np.random.default_rng([recipe.seed, index, 7])
    cluttered = bool(rng.random() >= recipe.plain_share)
    return ScenePlan(
        index=index, world_seed=recipe.seed * 1_000_000 + index, cluttered=cluttered,
        clutter=int(rng.integers(10, 71)) if cluttered else 0, rig_height_m=float(rng.uniform(0.35, 1.1)),
        day=int(rng.integers(0, recipe.max_day + 1)), lighting=_lighting(rng, cluttered),
        jpeg_quality=int(rng.integers(55, 96)) if rng.random() < 0.5 else 0,
        zoom_targets=tuple(int(z) for z in rng.integers(0, Z_MAX + 1, size=int(rng.integers(1, recipe.max_subjects + 1)))))


def _lighting(rng: np.random.Generator, cluttered: bool) -> Lighting:
    """Wide for cluttered scenes; the plain ones had 'a strong overhead lamp' (thesis 3.1.4.1)."""
    if not cluttered:
        return Lighting(gain=float(rng.uniform(0.9, 1.2)), white_balance=tuple(float(v) for v in rng.uniform(0.95, 1.05, 3)),
                        vignette=float(rng.uniform(0.0, 0.15)), blur_sigma=float(rng.choice([0.0, 0.0, 1.0])),
                        noise_sigma=float(rng.uniform(0.5, 3.0)))
    return Lighting(gain=float(rng.uniform(0.45, 1.5)), white_balance=tuple(float(v) for v in rng.uniform(0.7, 1.3, 3)),
                    vignette=float(rng.uniform(0.0, 0.5)), blur_sigma=float(rng.choice([0.0, 0.0, 0.0, 1.0, 2.0, 3.5])),
                    noise_sigma=float(rng.uniform(0.5, 8.0)))


def _assign_subsets(recipe: SynthRecipe, scenes: list[ScenePlan]) -> list[ScenePlan]:
    """Whole scenes to test (so test objects sit in scenes training never saw),
    then the other scenes' objects to train/val by object."""
    rng = np.random.default_rng([recipe.seed, 2])
    test_count = round(recipe.test_share * len(scenes))
    if recipe.test_share > 0 and len(scenes) > 1:
        test_count = max(1, test_count)
    test = set(rng.permutation(len(scenes))[:test_count].tolist())
    objects = [(s.index, k) for s in scenes if s.index not in test for k in range(len(s.zoom_targets))]
    val_count = round(recipe.val_share * len(objects))
    val = {objects[i] for i in rng.permutation(len(objects))[:val_count].tolist()}
    return [replace(s, subsets=tuple("test" if s.index in test else "val" if (s.index, k) in val else "train"
                                     for k in range(len(s.zoom_targets)))) for s in scenes]


def build_world(plan: ScenePlan, recipe: SynthRecipe) -> World:
    config = WorldConfig(rig_height_m=plan.rig_height_m, cluttered=plan.cluttered, clutter=plan.clutter,
                         focal_px=2.5 * recipe.capture_width, reference_width=recipe.capture_width)
    world = World.random_scene(plan.world_seed, config, subjects=len(plan.zoom_targets),
                               plant_share=recipe.plant_share)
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


def part_paths(root: Path, scene_id: str) -> tuple[Path, Path]:
    """The finished scene's rows (written last: its presence marks the scene done) and summary."""
    return root / "parts" / f"{scene_id}.csv", root / "parts" / f"{scene_id}.json"


def make_scene(plan: ScenePlan, recipe: SynthRecipe, root: Path,
               on_image: Callable[[], None] = lambda: None) -> SceneSummary:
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
    assert len(subjects) == len(plan.zoom_targets), "the world made another number of subjects than planned"
    for k, (subject, target, subset) in enumerate(zip(subjects, plan.zoom_targets, plan.subsets)):
        choose_lens(world, subject.id, plan.day, target, size)
        info = ObjectInfo(subject.id, plan.scene_id, subset, subject.is_plant, "sim")
        result = collect_object(rig, operator, info, settings, layout, np.random.default_rng([plan.world_seed, k]),
                                camera_matrix=world.camera_matrix(View(0.0, 0.0, 0, *size)),
                                witness=SimWitness(camera, subject.id), on_image=on_image)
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
    write_labels(csv_path, rebase(rows, root / "labels.csv", csv_path))


def _read_summary(root: Path, scene_id: str) -> SceneSummary:
    return SceneSummary(**json.loads(part_paths(root, scene_id)[1].read_text()))


def _read_rows(root: Path, scene_id: str) -> list[LabelRow]:
    csv_path = part_paths(root, scene_id)[0]
    return rebase(read_labels(csv_path), csv_path, root / "labels.csv")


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


def synthesise(recipe: SynthRecipe, root: Path, workers: int = 2,
               progress: Callable[[int, int], None] = lambda done, total: None) -> SynthReport:
    """Make (or finish making) the data set in ``root``. ``progress(done, total)``
    counts planned images of finished scenes, called as each scene finishes."""
    root = Path(root)
    _claim_folder(recipe, root)
    plans = plan_scenes(recipe)
    planned = {p.scene_id: recipe.per_object * len(p.zoom_targets) for p in plans}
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
    report = SynthReport(recipe, [done[p.scene_id] for p in plans], time.perf_counter() - started, made_now,
                         cpu_seconds)
    _assemble(root, report)
    return report


def _claim_folder(recipe: SynthRecipe, root: Path) -> None:
    """Write recipe.json, or check that the folder was started with the same recipe."""
    recipe_path = root / "recipe.json"
    if recipe_path.exists():
        try:
            existing = SynthRecipe.from_json(json.loads(recipe_path.read_text()), str(recipe_path))
        except json.JSONDecodeError as error:
            raise bad_input(recipe_path, f"is not JSON ({error}); remove the folder or use another --out") from None
        if existing != recipe:
            changed = [f.name for f in fields(SynthRecipe) if getattr(existing, f.name) != getattr(recipe, f.name)]
            raise bad_input(recipe_path, f"this folder holds a set made with other settings ({', '.join(changed)}); "
                                         f"use another --out, or the same settings to resume it")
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
    write_labels(root / "labels.csv", rows)
    try:
        report.problems = check_dataset(root)
    except BadInput as error:
        report.problems = error.problems
    atomic_write_text(root / "report.json", json.dumps(report_json(report, rows), indent=1, ensure_ascii=False) + "\n")


def report_json(report: SynthReport, rows: list[LabelRow]) -> dict:
    offsets = [r for r in rows if r.centred_image]
    error_px = [math.hypot(r.x_px - r.true_dx * r.width / 2, r.y_px - r.true_dy * r.height / 2) for r in offsets]
    return {
        "recipe": report.recipe.to_json(),
        "complete": not report.failed and not report.problems,
        "images": report.images, "planned": sum(s.wanted for s in report.scenes),
        "scenes": len(report.scenes), "failed_scenes": {s.scene_id: s.error for s in report.failed},
        "objects": len({r.object_id for r in rows}),
        "subsets": dict(Counter(r.subset for r in rows)),
        "objects_per_subset": dict(Counter(subset for _, subset in {(r.object_id, r.subset) for r in rows})),
        "plants": sum(r.is_plant for r in rows), "zoom_levels": dict(sorted(Counter(r.zoom for r in rows).items())),
        "failed_attempts": sum(s.failed_attempts for s in report.scenes),
        "label_error_px": {"median": float(np.median(error_px)) if error_px else None,
                           "p95": float(np.percentile(error_px, 95)) if error_px else None,
                           "note": "SIFT label against the world's truth, in pixels of the stored images"},
        # Without ../shared/data the "photo" plants are drawn as rosettes: the same recipe gives other images.
        "arabidopsis_photos": len(textures.arabidopsis_series()),
        "this_run": {"seconds": round(report.seconds, 1), "images": report.made_now,
                     "images_per_second": round(report.images_per_second, 3),
                     "cpu_seconds_per_image": round(report.cpu_seconds_per_image, 4)},
        "set_problems": [str(p) for p in report.problems],
        "capture_problems": [p for s in report.scenes for p in s.problems],
    }
