"""How a plant's run ends. A policy that never converges: the night goes
back to the view the policy itself scored best and saves that one, marked
``best_frame`` in the sidecar and the manifest, with the pose (and, simulated,
the truth) of that view; a run whose last view is its best saves it as it
stands. A move smaller than one motor step ends the run as converged, and so
does a policy that sends the head to and fro between two neighbouring motor
steps."""

from __future__ import annotations

import datetime as dt
import json

import pytest

from scheduler.captures import CaptureStore
from scheduler.night import BEST_FRAME, LoopSettings, NightContext, image_plant
from scheduler.rigs import build_rig
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_jax.action import Action, DeadBands
from tests.night_sites import shrink


class Scripted:
    """A policy that answers a fixed sequence of pan offsets, never "centred"."""

    name, model_id = "scripted", "scripted-v1"

    def __init__(self, offsets: list[float], bands: DeadBands = DeadBands()):
        self.offsets, self.bands, self.calls = offsets, bands, 0

    def __call__(self, frame, zoom_level=None) -> Action:
        dx = self.offsets[min(self.calls, len(self.offsets) - 1)]
        self.calls += 1
        return Action.from_offsets(dx, 0.0, 0, self.bands)


def one_plant(sim_site, policy, tmp_path):
    site = load_site(shrink(sim_site))
    roster = load_roster(site.roster_path, site.limits)
    built = build_rig(site, roster, 3)
    if callable(getattr(policy, "calibrate", None)):
        policy.calibrate(built, roster.plants[0])
    store = CaptureStore(tmp_path / "captures")
    start = dt.datetime(2026, 12, 4, 22, tzinfo=dt.UTC)
    ctx = NightContext(
        built.rig,
        built.calibration,
        policy,
        store,
        dt.date(2026, 12, 4),
        clock_to_time=lambda t: start + dt.timedelta(seconds=t),
        settings=LoopSettings(max_steps=4),
    )
    try:
        camera = built.rig.camera
        result = image_plant(ctx, roster.plants[0], lambda pid: {"dx": camera.truth(pid).dx})
    finally:
        built.close()
    return result, store


def test_the_best_view_is_saved_when_the_policy_never_converges(sim_site, tmp_path):
    result, store = one_plant(sim_site, Scripted([0.30, -0.20, 0.04, -0.15, 0.25]), tmp_path)
    assert result.status == "not_converged" and result.fallback == BEST_FRAME
    best = result.trace[2]
    assert (result.pose.pan, result.pose.tilt, result.pose.zoom) == pytest.approx(
        (best["pan"], best["tilt"], best["zoom"])
    )
    assert result.action.dx == pytest.approx(0.04), "the action recorded is the best view's"
    row = store.rows()[0]
    assert row["fallback"] == BEST_FRAME and float(row["pan"]) == pytest.approx(best["pan"])
    sidecar = json.loads((store.root / row["sidecar"]).read_text())
    assert sidecar["fallback"] == BEST_FRAME and len(sidecar["trace"]) == 5, "every step stays in the trace"
    assert sidecar["best_view_step"] == 2


def test_a_run_that_ends_on_its_best_view_saves_it_as_it_is(sim_site, tmp_path):
    result, _ = one_plant(sim_site, Scripted([0.30, 0.20, 0.15, 0.10, 0.05]), tmp_path)
    assert result.status == "not_converged" and result.fallback == "" and result.best_step is None
    last = result.trace[-1]
    assert (result.pose.pan, result.pose.tilt) == pytest.approx((last["pan"], last["tilt"]))


def test_a_move_under_one_motor_step_ends_the_run_as_converged(sim_site, tmp_path):
    """Zoomed in, a step of the head can be more than the dead-band; asked for
    less than half a step, the head would not move, and the frame would not change."""
    policy = Scripted([0.001], DeadBands(x=0.0005))
    result, store = one_plant(sim_site, policy, tmp_path)
    assert result.status == "converged" and result.steps == 0 and policy.calls == 1
    assert result.trace[-1]["pan_dir"] == 1 and result.trace[-1]["under_one_step"]
    assert store.rows()[0]["converged"] == "True"


def test_a_move_of_a_motor_step_or_more_is_made(sim_site, tmp_path):
    policy = Scripted([0.01, 0.001], DeadBands(x=0.0005))  # 0.01 of the half-frame: several steps
    result, _ = one_plant(sim_site, policy, tmp_path)
    assert result.status == "converged" and result.steps == 1 and policy.calls == 2
    assert result.trace[1]["pan"] > result.trace[0]["pan"]


class StepScripted(Scripted):
    """Pan offsets given in motor steps: each is turned into the normalised
    offset that the rig's calibration moves by that many steps from the plant
    (a fraction of the dead-band: zoomed in, a step is wider than it)."""

    def __init__(self, steps: list[float]):
        super().__init__([], DeadBands(x=0.0005))
        self.steps = steps

    def calibrate(self, built, plant) -> None:
        width, height = built.rig.camera.width, built.rig.camera.height
        pan, _ = built.calibration.offset_to_target(
            1.0, 0.0, width=width, height=height, zoom_level=plant.zoom, pan=plant.pan, tilt=plant.tilt
        )
        per_step = built.rig.gimbal.steps.pan / (pan - plant.pan)
        self.offsets = [n * per_step for n in self.steps]


def test_back_and_forth_between_two_motor_steps_ends_the_run_as_converged(sim_site, tmp_path):
    """Zoomed in, the plant's centre can lie between two motor steps, each
    past the dead-band from it: the policy would hover to the step limit."""
    policy = StepScripted([1.0, -1.0, 1.0, -1.0, 1.0])
    result, store = one_plant(sim_site, policy, tmp_path)
    assert result.status == "converged" and result.steps == 1 and policy.calls == 2
    assert result.trace[-1]["between_steps"] and result.fallback == "" and result.best_step is None
    assert result.pose.pan == pytest.approx(result.trace[1]["pan"]), "equal offsets: it stays where it is"
    assert store.rows()[0]["converged"] == "True"


def test_between_two_motor_steps_the_run_ends_on_the_one_nearer_centred(sim_site, tmp_path):
    policy = StepScripted([0.9, -1.2, 0.9, -1.2, 0.9])
    result, _ = one_plant(sim_site, policy, tmp_path)
    assert result.status == "converged" and result.steps == 1 and result.trace[-1]["between_steps"]
    first = result.trace[0]
    assert result.pose.pan == pytest.approx(first["pan"]), "the first view was nearer centred: it goes back"
    assert result.action.dx == pytest.approx(policy.offsets[0])


def test_to_and_fro_over_several_motor_steps_is_not_converged(sim_site, tmp_path):
    """A policy that swings the head further than one step is not taken as
    done: it may be a broken model, and the night's fallback is for that."""
    result, _ = one_plant(sim_site, StepScripted([3.0, -3.0, 3.0, -3.0, 3.0]), tmp_path)
    assert result.status == "not_converged" and result.steps == 4
    assert not any(step.get("between_steps") for step in result.trace)
