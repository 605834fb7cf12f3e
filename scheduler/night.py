"""One night's run (SPEC §9): for each enabled plant, move to its stored
pan/tilt/zoom, then loop frame → policy → move until the policy says the plant
is centred and framed or the step limit is reached, and save the image.

A plant that fails is recorded with its reason and the night goes on.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rig.calibration import Calibration
from rig.camera import CameraError
from rig.gimbal import GimbalError
from rig.rig import Pose, Rig
from rig.zoom import clamp_level
from scheduler.captures import CaptureStore
from scheduler.roster import Plant
from selfcam_jax.action import Action
from selfcam_jax.policy import Policy


@dataclass(frozen=True)
class LoopSettings:
    max_steps: int = 8
    conversion: str = "ray"


@dataclass
class PlantResult:
    plant: Plant
    status: str  # "converged", "not_converged" (image saved at the step limit), "failed" (no image)
    steps: int = 0
    pose: Pose | None = None
    action: Action | None = None
    rig_seconds: float = 0.0
    image: str = ""
    error: str = ""
    truth: dict | None = None  # the simulator's truth for the final view
    trace: list[dict] = field(default_factory=list)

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


def centre_plant(ctx: NightContext, plant: Plant, on_step: Callable[[int, Action], None] | None = None
                 ) -> tuple[np.ndarray, PlantResult]:
    """Drive the rig onto one plant; return the final frame and what happened."""
    rig, started = ctx.rig, ctx.rig.clock.now()
    pose = rig.move_to(plant.pan, plant.tilt, plant.zoom)
    result = PlantResult(plant, status="not_converged")
    for step in range(ctx.settings.max_steps + 1):
        frame = rig.frame()
        action = ctx.policy(frame, zoom_level=pose.zoom)
        _check_action(action)
        result.trace.append({"step": step, "pan": pose.pan, "tilt": pose.tilt, "zoom": pose.zoom, **action.as_dict()})
        result.action, result.steps = action, step
        if on_step:
            on_step(step, action)
        if action.converged:
            result.status = "converged"
            break
        if step == ctx.settings.max_steps:
            break
        pose = rig.move_to(*next_pose(ctx, frame, pose, action))
    result.pose = pose
    result.rig_seconds = rig.clock.now() - started
    return frame, result


def next_pose(ctx: NightContext, frame: np.ndarray, pose: Pose, action: Action) -> tuple[float, float, int]:
    """Where an action sends the head: the offset through the calibration,
    kept inside the soft limits; the zoom kept inside its levels."""
    height, width = frame.shape[:2]
    pan, tilt = ctx.calibration.offset_to_target(action.dx, action.dy, width=width, height=height,
                                                 zoom_level=pose.zoom, pan=pose.pan, tilt=pose.tilt,
                                                 method=ctx.settings.conversion)
    pan, tilt = ctx.rig.gimbal.limits.clamp(pan, tilt)
    return pan, tilt, clamp_level(pose.zoom + action.dz)


def _check_action(action: Action) -> None:
    if not all(math.isfinite(v) for v in (action.dx, action.dy)):
        raise ValueError(f"policy returned a non-finite offset dx={action.dx}, dy={action.dy}")


def image_plant(ctx: NightContext, plant: Plant, truth: Callable[[str], dict] | None = None,
                on_step: Callable[[int, Action], None] | None = None) -> PlantResult:
    """Centre one plant, save its image, sidecar and manifest row; a rig or
    policy failure is recorded as a failed row and does not stop the night."""
    try:
        frame, result = centre_plant(ctx, plant, on_step)
    except (GimbalError, CameraError, ValueError) as error:
        result = PlantResult(plant, status="failed", error=f"{type(error).__name__}: {error}")
        _record(ctx, result, taken=ctx.clock_to_time(ctx.rig.clock.now()))
        return result
    if truth is not None:
        result.truth = truth(plant.id)
    taken = ctx.clock_to_time(ctx.rig.clock.now())
    paths = ctx.store.paths(ctx.night, plant.id, taken)
    ctx.store.save(paths, frame, _sidecar(ctx, result, taken, paths.image.name))
    result.image = ctx.store.relative(paths.image)
    _record(ctx, result, taken, sidecar=ctx.store.relative(paths.sidecar))
    return result


def _sidecar(ctx: NightContext, result: PlantResult, taken: dt.datetime, image_name: str) -> dict:
    plant, pose = result.plant, result.pose
    return {
        "image": image_name, "plant_id": plant.id, "name": plant.name, "species": plant.species,
        "treatment": plant.treatment, "night": ctx.night.isoformat(), "time": taken.isoformat(),
        "timezone": str(taken.tzinfo), "pan": pose.pan, "tilt": pose.tilt, "zoom": pose.zoom,
        "stored_position": {"pan": plant.pan, "tilt": plant.tilt, "zoom": plant.zoom},
        "steps": result.steps, "converged": result.converged, "status": result.status,
        "policy": ctx.policy.name, "model_id": ctx.policy.model_id, "calibration_id": ctx.calibration.id,
        "conversion": ctx.settings.conversion, "rig_id": ctx.rig_id, "rig_seconds": result.rig_seconds,
        "final_action": result.action.as_dict() if result.action else None,
        "truth": result.truth, "trace": result.trace, **ctx.extra_sidecar,
    }


def _record(ctx: NightContext, result: PlantResult, taken: dt.datetime, sidecar: str = "") -> None:
    pose, truth = result.pose, result.truth or {}
    ctx.store.append({
        "night": ctx.night.isoformat(), "plant_id": result.plant.id, "status": result.status,
        "image": result.image, "sidecar": sidecar, "time": taken.isoformat(),
        "pan": pose.pan if pose else None, "tilt": pose.tilt if pose else None,
        "zoom": pose.zoom if pose else None, "steps": result.steps, "converged": result.converged,
        "policy": ctx.policy.name, "model_id": ctx.policy.model_id, "calibration_id": ctx.calibration.id,
        "rig_seconds": result.rig_seconds, "error": result.error,
        "truth_dx": truth.get("dx"), "truth_dy": truth.get("dy"), "truth_zoom": truth.get("optimal_zoom"),
    })
