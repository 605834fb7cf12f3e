"""One night's run: for each enabled plant, move to its stored
pan/tilt/zoom, then loop frame → policy → move until the policy says the plant
is centred and framed (or asks for a move under one motor step, which the head
cannot make, or back to a view one motor step away that it has seen: the
plant's centre lies between two steps) or the step limit is reached, and save the image.

What can go wrong, and what a night does about it:

- The camera or the gimbal drops out (CameraError, GimbalError): the plant is
  tried again from its stored position after a back-off on the rig's clock, a
  bounded number of times (the backends reconnect on the next call); then it
  is recorded as failed with the reason and the night goes on with the next
  plant. Several plants failing in a row means the device is gone: the night
  stops, every plant it did not try is recorded as failed with the reason,
  and a rerun completes the rest.
- The gimbal's port went away and did not come back within the driver's own
  reconnect window (GimbalGone): the plant is recorded as failed at once (a
  retry would wait as long again), the next plant tries to reconnect once
  more, and if that fails too the night stops as for a dead device.
- The policy misbehaves: it raises or returns NaN, oscillates (the offset on
  an axis flips sign without shrinking, four frames running, by more than a
  fifth of the half-frame), would take the camera away from the plant
  (further than ``max_wander_deg`` from the stored position), or does not
  converge within the step limit. With a fallback
  policy configured the plant is then framed again from its stored position
  by the classical policy, whose view is kept even unconverged (it hovers
  within a few pixels); if the classical policy misbehaves as well, the image
  is taken at the stored position. The manifest's ``fallback`` column says
  which framed the image ("classical", "stored_position") and its ``error``
  column why.
- The disk fills up: free space is checked before each plant against
  ``min_free_bytes``, and a write that fails for want of space stops the night
  cleanly; nothing half-written is left (every file is written atomically).
"""

from __future__ import annotations

import datetime as dt
import errno
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rig.calibration.model import Calibration
from rig.cameras import CameraError
from rig.gimbals.base import GimbalError, GimbalGone, LimitError, StepSize
from rig.rig import Pose, Rig
from rig.zoom import clamp_level
from scheduler.captures import CaptureStore, row_from_sidecar
from scheduler.roster import Plant
from selfcam_jax.action import Action
from selfcam_jax.policy import Policy

DEVICE_ERRORS = (CameraError, GimbalError)
NO_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
STORED_POSITION = "stored_position"
BEST_FRAME = "best_frame"  # a run that did not converge saved the view its policy scored best
GONE_PLANTS_TO_STOP = 2  # a gimbal gone on this many plants in a row is dead: its reconnects failed twice


@dataclass(frozen=True)
class LoopSettings:
    max_steps: int = 8
    conversion: str = "ray"
    max_wander_deg: float = 6.0  # farther than this from the stored position is another plant
    oscillation_min: float = 0.2  # swings smaller than this (share of the half-frame) are hovering


@dataclass(frozen=True)
class RetrySettings:
    attempts: int = 1  # tries per plant when the camera or gimbal fails
    backoff_s: float = 2.0  # wait before the second try; doubled before each next one
    max_backoff_s: float = 60.0
    stop_after_failed_plants: int = 0  # this many plants failing in a row stop the night; 0 = never

    def wait_before(self, attempt: int) -> float:
        """Seconds to wait before try number ``attempt`` (2, 3, ...)."""
        return min(self.backoff_s * 2 ** (attempt - 2), self.max_backoff_s)


class DiskFull(Exception):
    """Too little free space to save another capture; the night stops cleanly."""


@dataclass
class PlantResult:
    plant: Plant
    status: str  # "converged", "not_converged" (an image saved anyway), "failed" (no image)
    steps: int = 0
    pose: Pose | None = None
    action: Action | None = None
    rig_seconds: float = 0.0
    image: str = ""
    error: str = ""
    fallback: str = ""  # "", the fallback policy's name, "stored_position"; "+best_frame" when the best view was saved
    attempts: int = 1
    device_failure: bool = False  # failed because the camera or gimbal did
    device_gone: bool = False  # failed because the gimbal's port went away for good
    truth: dict | None = None  # the simulator's truth for the final view
    trace: list[dict] = field(default_factory=list)
    policy_runs: list[dict] = field(default_factory=list)  # each policy tried: name, outcome, steps
    best_step: int | None = None  # not converged: the move whose view was saved, when not the last

    @property
    def converged(self) -> bool:
        return self.status == "converged"


@dataclass
class NightContext:
    """Everything a night needs, built by the caller (the CLI or the service)."""

    rig: Rig
    calibration: Calibration
    policy: Policy
    store: CaptureStore
    night: dt.date
    clock_to_time: Callable[[float], dt.datetime]  # rig clock seconds → aware timestamp
    settings: LoopSettings = LoopSettings()
    rig_id: str = ""
    extra_sidecar: dict = field(default_factory=dict)
    fallback_policy: Policy | None = None  # None: no fallbacks, a misbehaving policy fails the plant
    retry: RetrySettings = RetrySettings()
    min_free_bytes: int = 0
    free_bytes: Callable[[], int] | None = None  # default: the captures folder's file system
    on_event: Callable[..., None] = lambda event, **fields: None  # retries and results, for the journal
    save_upsampled: bool = False  # save the policy's scaled view instead of the camera's own pixels of it
    # called with (plant, pose, frame, policy) for every frame a policy sees: the flywheel's pairs
    # (scheduler/pairs.py); it must not raise, and may only read the frame (it is the policy's input)
    keep_frame: Callable[[Plant, Pose, np.ndarray, Policy], None] | None = None


@dataclass(frozen=True)
class SeenView:
    """A view a policy run looked at, and how near done the policy judged it:
    the smallest offset, a zoom step counting as a twentieth of the frame per level."""

    step: int
    pose: Pose
    action: Action

    @property
    def score(self) -> float:
        return math.hypot(self.action.dx, self.action.dy) + 0.05 * abs(self.action.dz)


@dataclass
class PolicyRun:
    """One policy's loop on one plant."""

    policy: Policy
    outcome: str  # "converged", "not_converged" (behaved, hit the step limit) or "misbehaved"
    reason: str = ""
    frame: np.ndarray | None = None
    pose: Pose | None = None
    action: Action | None = None
    steps: int = 0
    trace: list[dict] = field(default_factory=list)
    best: SeenView | None = None  # the view the policy itself judged nearest done so far
    best_step: int | None = None  # the step whose view the run ended on, when not its last
    seen: dict[tuple[float, float, int], SeenView] = field(default_factory=dict)  # by the pose in motor steps

    def consider(self, view: SeenView, where: tuple[float, float, int]) -> None:
        """Remember a view by its pose in motor steps (``stepped``), and whether it is the best so far."""
        self.seen[where] = view
        if self.best is None or view.score < self.best.score:
            self.best = view


def centre_plant(
    ctx: NightContext, plant: Plant, on_step: Callable[[int, Action], None] | None = None
) -> tuple[np.ndarray, PlantResult]:
    """Drive the rig onto one plant; return the final frame and what happened."""
    started = ctx.rig.clock.now()
    if ctx.fallback_policy is None:
        run = drive(ctx, plant, ctx.policy, on_step, checked=False)
        frame, result = run.frame, _result(plant, run, fallback="")
    else:
        frame, result = _centre_with_fallbacks(ctx, plant, on_step)
    result.rig_seconds = ctx.rig.clock.now() - started
    return frame, result


def _centre_with_fallbacks(ctx: NightContext, plant: Plant, on_step) -> tuple[np.ndarray, PlantResult]:
    """The configured policy; unless it converged, the fallback policy, whose
    view is kept unless it misbehaved too; then the stored position."""
    runs = [drive(ctx, plant, ctx.policy, on_step, checked=True)]
    if runs[-1].outcome != "converged" and ctx.fallback_policy.name != ctx.policy.name:
        runs.append(drive(ctx, plant, ctx.fallback_policy, on_step, checked=True))
    last = runs[-1]
    reasons = "; ".join(f"{r.policy.name}: {r.reason}" for r in runs if r.outcome != "converged")
    if last.outcome == "misbehaved":
        pose = ctx.rig.move_to(plant.pan, plant.tilt, plant.zoom)
        result = PlantResult(plant, status="not_converged", pose=pose, fallback=STORED_POSITION, error=reasons)
        frame = ctx.rig.frame()
    else:
        result = _result(plant, last, fallback="" if last.policy is ctx.policy else last.policy.name, error=reasons)
        frame = last.frame
    result.trace = [step for run in runs for step in run.trace]
    result.policy_runs = [
        {
            "policy": r.policy.name,
            "model_id": r.policy.model_id,
            "outcome": r.outcome,
            "reason": r.reason,
            "steps": r.steps,
        }
        for r in runs
    ]
    return frame, result


def _result(plant: Plant, run: PolicyRun, fallback: str, error: str = "") -> PlantResult:
    if run.best_step is not None:  # said in the manifest's fallback column as in the sidecar
        fallback = "+".join(part for part in (fallback, BEST_FRAME) if part)
    return PlantResult(
        plant,
        status="converged" if run.outcome == "converged" else "not_converged",
        steps=run.steps,
        pose=run.pose,
        action=run.action,
        fallback=fallback,
        error=error,
        trace=list(run.trace),
        best_step=run.best_step,
    )


def drive(
    ctx: NightContext, plant: Plant, policy: Policy, on_step: Callable[[int, Action], None] | None, checked: bool
) -> PolicyRun:
    """One policy's loop from the stored position. ``checked``: a misbehaving
    policy ends its run as "misbehaved" (else its ValueError fails the plant,
    and it may wander and oscillate until the step limit)."""
    rig, steps = ctx.rig, ctx.rig.gimbal.steps
    pose = rig.move_to(plant.pan, plant.tilt, plant.zoom)
    run = PolicyRun(policy, outcome="not_converged", pose=pose)
    for step in range(ctx.settings.max_steps + 1):
        run.frame = rig.frame()
        if ctx.keep_frame:
            ctx.keep_frame(plant, pose, run.frame, policy)
        action, problem = _ask(policy, run.frame, pose.zoom, checked)
        if problem:
            return _misbehaved(run, f"at move {step}: {problem}")
        run.trace.append(
            {
                "step": step,
                "policy": policy.name,
                "pan": pose.pan,
                "tilt": pose.tilt,
                "zoom": pose.zoom,
                **action.as_dict(),
            }
        )
        run.action, run.steps = action, step
        view, here = SeenView(step, pose, action), stepped(steps, (pose.pan, pose.tilt, pose.zoom))
        run.consider(view, here)
        if on_step:
            on_step(step, action)
        if action.converged:
            run.outcome = "converged"
            return run
        problem = oscillation(run.trace, ctx.settings.oscillation_min) if checked else None
        if problem:
            return _misbehaved(run, problem)
        if step == ctx.settings.max_steps:
            run.reason = f"not converged in {ctx.settings.max_steps} moves"
            return _back_to_best(ctx, run)
        target = next_pose(ctx, run.frame, pose, action)
        problem = wander(plant, target, ctx.settings.max_wander_deg) if checked else None
        if problem:
            return _misbehaved(run, f"at move {step}: {problem}")
        aimed = stepped(steps, target)
        if aimed == here:
            # The move rounds to no motor step on either axis and keeps the zoom:
            # zoomed in, one step can be more than the dead-band, and the head
            # is as near the asked-for view as it can step.
            run.outcome, run.trace[-1]["under_one_step"] = "converged", True
            return run
        back_to = run.seen.get(aimed)
        if back_to is not None and one_step_apart(steps, here, aimed):
            # The asked-for view lies between two motor steps, and the policy
            # sends the head to and fro between them: it is as near as it can
            # step, so the run ends on the one of the two it scored nearer done.
            run.outcome, run.trace[-1]["between_steps"] = "converged", True
            return run if view.score <= back_to.score else _back_to(ctx, run, back_to)
        pose = run.pose = rig.move_to(*target)
    return run


def _back_to_best(ctx: NightContext, run: PolicyRun) -> PolicyRun:
    """A run that did not converge ends on the view its policy scored best:
    the rig goes back there, so the saved image, its pose and (on the
    simulator) its truth all belong to that view."""
    if run.best.step == run.steps:
        return run
    run.best_step = run.best.step
    run.reason += f"; saved the best view it saw (move {run.best.step})"
    return _back_to(ctx, run, run.best)


def _back_to(ctx: NightContext, run: PolicyRun, view: SeenView) -> PolicyRun:
    """The run ends on an earlier view: the rig goes back to it and takes its frame again."""
    run.pose = ctx.rig.move_to(view.pose.pan, view.pose.tilt, view.pose.zoom)
    run.frame, run.action = ctx.rig.frame(), view.action
    return run


def _misbehaved(run: PolicyRun, reason: str) -> PolicyRun:
    run.outcome, run.reason = "misbehaved", reason
    return run


def _ask(policy: Policy, frame: np.ndarray, zoom: int, checked: bool) -> tuple[Action | None, str]:
    """The policy's action, or (None, what went wrong) when it misbehaves and
    ``checked`` (unchecked, its error propagates)."""
    try:
        action = policy(frame, zoom_level=zoom)
        _check_action(action)
    except DEVICE_ERRORS:
        raise
    except Exception as error:  # any failure of a model is the model's, not the night's
        if not checked:
            raise
        return None, f"{type(error).__name__}: {error}"
    return action, ""


def oscillation(trace: list[dict], smallest: float) -> str:
    """Why the loop is oscillating, or "": over the last four frames, taken at
    one zoom level (offsets at different levels are different angles), the pan
    or tilt offset alternates in sign without shrinking (a loop that converges
    shrinks it by more than a fifth a frame), and never comes within
    ``smallest`` of the centre. Smaller swings are hovering around the plant:
    the step limit ends those with a usable view. Zoom is left out: going in
    and out by a level or two around a plant cut by the frame keeps it centred."""
    last = trace[-4:]
    if len(last) < 4 or len({step["zoom"] for step in last}) > 1:
        return ""
    for key in ("dx", "dy"):
        values = [step[key] for step in last]
        if min(abs(v) for v in values) < smallest:
            continue
        alternating = all(a * b < 0 for a, b in zip(values, values[1:]))
        not_shrinking = all(abs(b) >= 0.8 * abs(a) for a, b in zip(values, values[1:]))
        if alternating and not_shrinking:
            return f"oscillating: {key} went " + ", ".join(f"{v:+.3g}" for v in values)
    return ""


def wander(plant: Plant, target: tuple[float, float, int], limit: float) -> str:
    pan, tilt, _ = target
    away = max(abs(pan - plant.pan), abs(tilt - plant.tilt))
    if away <= limit:
        return ""
    return (
        f"would move to pan {pan:.2f}°, tilt {tilt:.2f}°, {away:.1f}° from the stored position "
        f"(more than max_wander_deg = {limit:g}°: another plant's place)"
    )


def next_pose(ctx: NightContext, frame: np.ndarray, pose: Pose, action: Action) -> tuple[float, float, int]:
    """Where an action sends the head: the offset through the calibration,
    kept inside the soft limits; the zoom kept inside its levels."""
    height, width = frame.shape[:2]
    pan, tilt = ctx.calibration.offset_to_target(
        action.dx,
        action.dy,
        width=width,
        height=height,
        zoom_level=pose.zoom,
        pan=pose.pan,
        tilt=pose.tilt,
        method=ctx.settings.conversion,
    )
    pan, tilt = ctx.rig.gimbal.limits.clamp(pan, tilt)
    return pan, tilt, clamp_level(pose.zoom + action.dz)


def stepped(steps: StepSize, view: tuple[float, float, int]) -> tuple[float, float, int]:
    """(pan, tilt, zoom) with pan and tilt rounded to the motor steps the head can reach."""
    pan, tilt, zoom = view
    return (*steps.quantise(pan, tilt), zoom)


def one_step_apart(steps: StepSize, here: tuple[float, float, int], there: tuple[float, float, int]) -> bool:
    """Whether two views (``stepped``) are at one zoom level and at most one motor step apart on each axis."""
    (pan, tilt, zoom), (other_pan, other_tilt, other_zoom) = here, there
    # Both are whole steps: under 1.5 steps apart is at most one, whatever the rounding of the floats.
    near = abs(pan - other_pan) < 1.5 * steps.pan and abs(tilt - other_tilt) < 1.5 * steps.tilt
    return zoom == other_zoom and near


def _check_action(action: Action) -> None:
    if not all(math.isfinite(v) for v in (action.dx, action.dy, action.dz)):
        raise ValueError(f"policy returned a non-finite offset dx={action.dx}, dy={action.dy}, dz={action.dz}")


def image_plant(
    ctx: NightContext,
    plant: Plant,
    truth: Callable[[str], dict] | None = None,
    on_step: Callable[[int, Action], None] | None = None,
) -> PlantResult:
    """Centre one plant, save its image, sidecar and manifest row. A camera or
    gimbal failure is retried (``ctx.retry``), then recorded as a failed row;
    it does not stop the night. Raises DiskFull when the image cannot be saved
    for want of space."""
    failures: list[str] = []
    for attempt in range(1, ctx.retry.attempts + 1):
        if attempt > 1:
            wait = ctx.retry.wait_before(attempt)
            ctx.on_event("retry", plant=plant.id, attempt=attempt, after_s=wait, error=failures[-1])
            ctx.rig.clock.sleep(wait)
        try:
            frame, result = centre_plant(ctx, plant, on_step)
            break
        except LimitError as error:  # a bug or a bad config: trying again would do the same
            return _failed(ctx, plant, f"{type(error).__name__}: {error}", attempt)
        except GimbalGone as error:  # the driver's reconnect window has passed: a retry would wait it out again
            return _failed(ctx, plant, f"{type(error).__name__}: {error}", attempt, device=True, gone=True)
        except DEVICE_ERRORS as error:
            failures.append(f"{type(error).__name__}: {error}")
        except ValueError as error:  # a policy's bad output, with fallbacks off
            return _failed(ctx, plant, f"{type(error).__name__}: {error}", attempt)
    else:
        tries = f" ({ctx.retry.attempts} tries)" if ctx.retry.attempts > 1 else ""
        return _failed(ctx, plant, failures[-1] + tries, ctx.retry.attempts, device=True)
    result.attempts = attempt
    if truth is not None:
        result.truth = truth(plant.id)
    _save(ctx, frame if ctx.save_upsampled else ctx.rig.last_view_pixels(), result)
    return result


def _failed(
    ctx: NightContext, plant: Plant, error: str, attempts: int, device: bool = False, gone: bool = False
) -> PlantResult:
    result = PlantResult(
        plant, status="failed", error=error, attempts=attempts, device_failure=device, device_gone=gone
    )
    taken = ctx.clock_to_time(ctx.rig.clock.now())
    ctx.store.append(_record(ctx, result, taken))
    ctx.on_event("plant", plant=plant.id, status=result.status, image="", error=error, fallback="", attempts=attempts)
    return result


def _save(ctx: NightContext, frame: np.ndarray, result: PlantResult) -> None:
    taken = ctx.clock_to_time(ctx.rig.clock.now())
    paths = ctx.store.paths(ctx.night, result.plant.id, taken)
    sidecar = _sidecar(ctx, result, taken, paths.image.name)
    try:
        ctx.store.save(paths, frame, sidecar)
    except OSError as error:
        if not paths.image.exists():  # the capture never committed: leave no sidecar without its image
            paths.sidecar.unlink(missing_ok=True)
        if error.errno in NO_SPACE_ERRNOS:
            raise DiskFull(f"could not save {paths.image.name}: {error.strerror} ({ctx.store.root})") from error
        raise
    result.image = ctx.store.relative(paths.image)
    ctx.store.append(row_from_sidecar(sidecar, result.image, ctx.store.relative(paths.sidecar)))
    ctx.on_event(
        "plant",
        plant=result.plant.id,
        status=result.status,
        image=result.image,
        error=result.error,
        fallback=result.fallback,
        attempts=result.attempts,
    )


class NightWatcher:
    """What a caller sees of a night as it goes (progress bars, logs); the
    defaults ignore it."""

    def step(self, plant: Plant, step: int, action: Action) -> None:
        pass

    def plant_done(self, result: PlantResult) -> None:
        pass


@dataclass
class NightProgress:
    results: list[PlantResult] = field(default_factory=list)
    stopped: str = ""  # why the night stopped before its last plant: "disk", "devices", "lights", "signal"
    message: str = ""


def image_night(
    ctx: NightContext,
    plants: list[Plant],
    truth: Callable[[str], dict] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    watcher: NightWatcher = NightWatcher(),
) -> NightProgress:
    """Image the plants in order until done, or until a stop request, too
    little disk, or a device that keeps failing stops the night cleanly."""
    progress = NightProgress()
    failed_in_a_row = gone_in_a_row = 0
    for index, plant in enumerate(plants):
        if should_stop():
            return _stop(progress, "signal", f"asked to stop before {plant.id}")
        try:
            check_free_space(ctx)
            result = image_plant(ctx, plant, truth, functools.partial(watcher.step, plant))
        except DiskFull as error:
            return _stop(progress, "disk", f"{error}; free some space and run the night again to finish it")
        progress.results.append(result)
        watcher.plant_done(result)
        failed_in_a_row = failed_in_a_row + 1 if result.device_failure else 0
        gone_in_a_row = gone_in_a_row + 1 if result.device_gone else 0
        if gone_in_a_row >= GONE_PLANTS_TO_STOP:
            message = f"the gimbal is gone (last: {result.error}); check it and run the night again"
        elif 0 < ctx.retry.stop_after_failed_plants <= failed_in_a_row:
            message = (
                f"{failed_in_a_row} plants in a row failed on the camera or gimbal (last: {result.error}); "
                "check them and run the night again"
            )
        else:
            continue
        _record_untried(ctx, plants[index + 1 :], progress, watcher, message)
        return _stop(progress, "devices", message)
    return progress


def stopped_before_start(
    ctx: NightContext, plants: list[Plant], watcher: NightWatcher, reason: str, message: str
) -> NightProgress:
    """A night that cannot begin (its lamp stays dark): every plant recorded as not tried."""
    progress = NightProgress()
    _record_untried(ctx, plants, progress, watcher, message)
    return _stop(progress, reason, message)


def _record_untried(
    ctx: NightContext, plants: list[Plant], progress: NightProgress, watcher: NightWatcher, why: str
) -> None:
    """A night stopped for its devices still accounts for every plant: each one
    it will not try gets a failed row saying why (a rerun tries them again)."""
    for plant in plants:
        result = _failed(ctx, plant, f"not tried: the night stopped: {why}", attempts=0, device=True)
        progress.results.append(result)
        watcher.plant_done(result)


def _stop(progress: NightProgress, reason: str, message: str) -> NightProgress:
    progress.stopped, progress.message = reason, message
    return progress


def check_free_space(ctx: NightContext) -> None:
    """Raise DiskFull when the captures folder has less than ``min_free_bytes`` free."""
    if ctx.min_free_bytes <= 0:
        return
    free = ctx.free_bytes() if ctx.free_bytes else ctx.store.free_bytes()
    if free < ctx.min_free_bytes:
        raise DiskFull(
            f"only {free / 1e6:.0f} MB free in {ctx.store.root}, below the site's "
            f"min_free_mb = {ctx.min_free_bytes / 1e6:.0f}"
        )


def _record(ctx: NightContext, result: PlantResult, taken: dt.datetime) -> dict:
    """What the sidecar and the manifest row share."""
    pose, truth = result.pose, result.truth or {}
    return {
        "night": ctx.night.isoformat(),
        "plant_id": result.plant.id,
        "status": result.status,
        "time": taken.isoformat(),
        "pan": pose.pan if pose else None,
        "tilt": pose.tilt if pose else None,
        "zoom": pose.zoom if pose else None,
        "steps": result.steps,
        "converged": result.converged,
        "policy": ctx.policy.name,
        "model_id": ctx.policy.model_id,
        "calibration_id": ctx.calibration.id,
        "rig_seconds": result.rig_seconds,
        "fallback": result.fallback,
        "error": result.error,
        "truth_dx": truth.get("dx"),
        "truth_dy": truth.get("dy"),
        "truth_zoom": truth.get("optimal_zoom"),
    }


def _sidecar(ctx: NightContext, result: PlantResult, taken: dt.datetime, image_name: str) -> dict:
    plant = result.plant
    record = {key: value for key, value in _record(ctx, result, taken).items() if not key.startswith("truth_")}
    return {
        "image": image_name,
        **record,
        "name": plant.name,
        "species": plant.species,
        "treatment": plant.treatment,
        "timezone": str(taken.tzinfo),
        "stored_position": {"pan": plant.pan, "tilt": plant.tilt, "zoom": plant.zoom},
        "conversion": ctx.settings.conversion,
        "rig_id": ctx.rig_id,
        "attempts": result.attempts,
        "final_action": result.action.as_dict() if result.action else None,
        "best_view_step": result.best_step,
        "saved_pixels": "upsampled" if ctx.save_upsampled else ctx.rig.zoom.pixels,
        "sensor_size": list(ctx.rig.camera.resolution),
        "policy_runs": result.policy_runs,
        "truth": result.truth,
        "trace": result.trace,
        **ctx.extra_sidecar,
    }
