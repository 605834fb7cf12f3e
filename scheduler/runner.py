"""A whole night for a site, as ``selfcam night`` and the service run it:
take the rig lock, open the night's run in the journal (or take up the one a
crash, a stop or a restart left unfinished; run by hand, also one that
finished with plants failed), put right what a crash left, build the rig and
the policies, image the plants that remain, close the run.

A rerun therefore completes the remaining plants: a plant whose image is on
disk in this run is never imaged again, and one that failed is tried again.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rig.cameras import CameraError
from rig.gimbals.base import GimbalError
from scheduler.captures import CaptureStore
from scheduler.journal import Journal, Recovery, Run, recover
from scheduler.lighting import LightSettings, light_the_bench, switch_off
from scheduler.locks import RIG_LOCK, exclusive
from scheduler.night import (
    LoopSettings,
    NightContext,
    NightProgress,
    NightWatcher,
    PlantResult,
    RetrySettings,
    image_night,
    stopped_before_start,
)
from scheduler.pairs import PairKeeper, label_site_night
from scheduler.rigs import BuiltRig, build_rig, sim_start_time
from scheduler.roster import Plant, Roster
from scheduler.site import Site
from selfcam_jax.action import Action, DeadBands
from selfcam_jax.classical import ClassicalPolicy
from selfcam_jax.policy import Policy, load_policy
from validation.problems import bad_input
from validation.toml import resolve

log = logging.getLogger("selfcam.night")

STATE_FOLDER = ".selfcam"


@dataclass(frozen=True)
class NightRequest:
    site: Site
    roster: Roster
    night: dt.date
    day: int  # days since planting (the simulated rig's growth stage)
    out: Path | None = None  # captures folder; None = the site's
    policy: str | None = None  # None = the site's
    max_steps: int | None = None
    origin: str = "manual"  # or "schedule"
    scheduled_for: str | None = None  # the schedule's fire time (ISO) this night is run for
    fresh: bool = False  # a new run even when an unfinished one could be taken up
    lock_wait_s: float = 0.0


@dataclass
class NightOutcome:
    night: dt.date
    run: Run | None
    recovery: Recovery = field(default_factory=Recovery)
    resumed: bool = False
    already_done: list[str] = field(default_factory=list)  # plants this run imaged before this process
    progress: NightProgress = field(default_factory=NightProgress)
    skipped: str = ""  # why nothing was done

    @property
    def results(self) -> list[PlantResult]:
        return self.progress.results

    @property
    def complete(self) -> bool:
        """Every plant has its image for this run."""
        return not self.progress.stopped and not any(r.status == "failed" for r in self.results)


@dataclass(frozen=True)
class NightHooks:
    """Where fault injection (bench.soak) swaps parts; the defaults are the real ones."""

    build_rig: Callable[[Site, Roster, int], BuiltRig] = build_rig
    wrap_policy: Callable[[Policy], Policy] = lambda policy: policy
    wrap_fallback: Callable[[Policy], Policy] = lambda policy: policy
    free_bytes: Callable[[], int] | None = None


def state_dir(site: Site) -> Path:
    """The site's state folder: job store, locks, the service's log."""
    value = site.site.state
    return resolve(site.path, value) if value else site.output / STATE_FOLDER


def sim_day(site: Site, night: dt.date) -> int:
    return max(0, (night - dt.date.fromisoformat(site.sim.planted)).days)


def make_policy(site: Site, requested: str | None = None) -> Policy:
    name = requested or site.policy.name
    if name == "classical":
        return classical_policy(site)
    # "learned": the flywheel registry's current model (docs/flywheel.md), else the shipped one (None).
    from scheduler.flywheel import current_model_folder  # flywheel imports this module's state_dir

    try:
        return load_policy(current_model_folder(site) if name == "learned" else name)
    except (FileNotFoundError, ModuleNotFoundError) as error:
        raise bad_input("policy", f"cannot load {name!r}: {error}; use --policy classical") from None


def classical_policy(site: Site) -> ClassicalPolicy:
    bands = DeadBands(x=site.policy.deadband_x, y=site.policy.deadband_y, zoom=1)
    return ClassicalPolicy(bands=bands)


def run_night(
    request: NightRequest,
    should_stop: Callable[[], bool] = lambda: False,
    watcher: NightWatcher = NightWatcher(),
    hooks: NightHooks = NightHooks(),
    on_start: Callable[[NightOutcome, list[Plant]], None] = lambda outcome, plants: None,
) -> NightOutcome:
    """Run (or finish) one night. Raises locks.Busy when another process drives the rig."""
    site = request.site
    policy = hooks.wrap_policy(make_policy(site, request.policy))
    with exclusive(
        state_dir(site) / RIG_LOCK,
        f"night {request.night} ({request.origin})",
        wait_s=request.lock_wait_s,
        give_up=should_stop,
    ):
        store = CaptureStore(request.out or site.output)
        journal = Journal(store.root, request.night)
        outcome = _open_run(journal, request, policy)
        if outcome.run is None:
            log.info("night %s: %s", request.night, outcome.skipped)
            return outcome
        outcome.recovery = recover(store, journal, outcome.run)
        if outcome.recovery:
            log.warning("night %s: after a crash, %s", request.night, outcome.recovery.describe())
        outcome.already_done = sorted(outcome.run.done)
        remaining = [p for p in request.roster.enabled if p.id not in outcome.run.done]
        on_start(outcome, remaining)
        if remaining:
            outcome.progress = _image(
                request, policy, store, journal, outcome.run, remaining, should_stop, watcher, hooks
            )
        _close(journal, outcome)
        if request.site.flywheel.keep_pairs and outcome.progress.results:
            _label_pairs(request, store)
    return outcome


def _label_pairs(request: NightRequest, store: CaptureStore) -> None:
    """Label the night's kept frames (docs/flywheel.md); the night's images are
    saved and its run closed already, so a failure here only costs the pairs."""
    try:
        summary = label_site_night(request.site, store.root, request.night)
    except (OSError, ValueError) as error:
        log.warning("night %s: labelling the pairs failed: %s: %s", request.night, type(error).__name__, error)
        return
    log.info(
        "night %s: %d labelled pair(s) from %d plant(s), rejected %s",
        request.night,
        summary["pairs"],
        summary["plants_with_pairs"],
        summary["rejected"] or "none",
    )


def _open_run(journal: Journal, request: NightRequest, policy: Policy) -> NightOutcome:
    if request.scheduled_for:
        served = journal.serving(request.scheduled_for)
        if served is not None and served.finished:
            return NightOutcome(
                request.night, None, skipped=f"already imaged for {request.scheduled_for} (run {served.id})"
            )
    # the schedule images a night in full; a person asking again wants what is missing
    to_take_up = None if request.fresh else journal.to_take_up(failed_too=request.origin == "manual")
    if to_take_up is not None:
        log.info("night %s: taking up run %s (%s)", request.night, to_take_up.id, to_take_up.state)
        return NightOutcome(request.night, journal.resume(to_take_up, request.scheduled_for), resumed=True)
    run = journal.start_run(request.origin, [p.id for p in request.roster.enabled], policy.name, request.scheduled_for)
    log.info("night %s: run %s started (%s)", request.night, run.id, request.origin)
    return NightOutcome(request.night, run)


def _image(
    request: NightRequest,
    policy: Policy,
    store: CaptureStore,
    journal: Journal,
    run: Run,
    plants: list[Plant],
    should_stop,
    watcher: NightWatcher,
    hooks: NightHooks,
) -> NightProgress:
    built = _open_rig(request, hooks, journal, run, should_stop)
    if isinstance(built, NightProgress):
        return built
    keeper = _pair_keeper(request.site, store, request.night, run)
    try:
        ctx = _context(request, built, policy, store, journal, run, hooks, keeper)
        dark = light_the_bench(built.lights, built.rig, LightSettings.of(request.site))
        if dark:
            return stopped_before_start(ctx, plants, watcher, "lights", dark)
        watching = _KeepingWatcher(watcher, keeper) if keeper else watcher
        return image_night(ctx, plants, _truth(built) if built.simulated else None, should_stop, watching)
    finally:
        switch_off(built.lights)  # after the last plant, and on any stop
        built.close()
        if keeper:
            keeper.close()


def _pair_keeper(site: Site, store: CaptureStore, night: dt.date, run: Run) -> PairKeeper | None:
    """The night's pair keeper when the site keeps pairs ([flywheel] keep_pairs)."""
    if not site.flywheel.keep_pairs:
        return None
    return PairKeeper(store.root, night, site.flywheel.pairs_width, site.flywheel.pairs_max_mb * 1_000_000, run.id)


class _KeepingWatcher(NightWatcher):
    """The caller's watcher, and the pair keeper told each plant's result."""

    def __init__(self, inner: NightWatcher, keeper: PairKeeper):
        self.inner, self.keeper = inner, keeper

    def step(self, plant: Plant, step: int, action: Action) -> None:
        self.inner.step(plant, step, action)

    def plant_done(self, result: PlantResult) -> None:
        self.keeper.plant_done(result)
        self.inner.plant_done(result)


def _open_rig(
    request: NightRequest, hooks: NightHooks, journal: Journal, run: Run, should_stop: Callable[[], bool]
) -> BuiltRig | NightProgress:
    """Build the rig, trying again with the night's back-off when a device is
    not there yet (a USB camera or serial adapter still enumerating after a
    power cut); if it never comes, the night stops as for a dead device."""
    retry, attempt = retry_settings(request.site), 1
    while True:
        try:
            return hooks.build_rig(request.site, request.roster, request.day)
        except (CameraError, GimbalError, OSError) as error:
            problem = f"opening the rig: {type(error).__name__}: {error}"
        if attempt == retry.attempts or should_stop():
            return NightProgress(
                stopped="devices",
                message=f"{problem} ({attempt} tries); check the camera and the gimbal, then run the night again",
            )
        attempt += 1
        wait = retry.wait_before(attempt)
        journal.append("retry", run.id, plant="", attempt=attempt, after_s=wait, error=problem)
        log.warning("%s; trying again in %.0f s", problem, wait)
        time.sleep(wait)


def retry_settings(site: Site) -> RetrySettings:
    return RetrySettings(
        attempts=site.site.device_retries + 1,
        backoff_s=site.site.retry_backoff_s,
        stop_after_failed_plants=site.site.stop_after_failed_plants,
    )


def _context(
    request: NightRequest,
    built: BuiltRig,
    policy: Policy,
    store: CaptureStore,
    journal: Journal,
    run: Run,
    hooks: NightHooks,
    keeper: PairKeeper | None = None,
) -> NightContext:
    site, rig = request.site, built.rig
    start = _sim_start(site, store, request.night) if built.simulated else dt.datetime.now(site.timezone)
    zero = rig.clock.now()
    settings = LoopSettings(
        max_steps=request.max_steps or site.policy.max_steps,
        conversion=site.policy.conversion,
        max_wander_deg=site.site.max_wander_deg,
    )
    retry = retry_settings(site)

    def on_event(event: str, **fields) -> None:
        journal.append(event, run.id, **fields)
        if event == "retry":
            log.warning(
                "%s: %s; trying again in %.0f s (try %d)",
                fields["plant"],
                fields["error"],
                fields["after_s"],
                fields["attempt"],
            )

    extra = {"run": run.id, **({"day": request.day} if built.simulated else {})}
    return NightContext(
        rig,
        built.calibration,
        policy,
        store,
        request.night,
        clock_to_time=lambda t: start + dt.timedelta(seconds=t - zero),
        settings=settings,
        rig_id=site.rig_id,
        extra_sidecar=extra,
        fallback_policy=hooks.wrap_fallback(classical_policy(site)),
        retry=retry,
        min_free_bytes=site.site.min_free_mb * 1_000_000,
        save_upsampled=site.camera.save_upsampled,
        free_bytes=hooks.free_bytes,
        on_event=on_event,
        keep_frame=keeper.keep_frame if keeper else None,
    )


def _sim_start(site: Site, store: CaptureStore, night: dt.date) -> dt.datetime:
    """The simulated night's start time, or, when the night is taken up again,
    a second after its last attempt: simulated time, too, only goes forward."""
    times = [
        dt.datetime.fromisoformat(row["time"])
        for row in store.rows()
        if row.get("night") == night.isoformat() and row.get("time")
    ]
    start = sim_start_time(site, night)
    return max([start] + [t + dt.timedelta(seconds=1) for t in times])


def _truth(built: BuiltRig) -> Callable[[str], dict]:
    camera, zoom = built.rig.camera, built.rig.zoom

    def truth(plant_id: str) -> dict:
        t = camera.truth(plant_id)
        return {
            "dx": t.dx,
            "dy": t.dy,
            "optimal_zoom": t.optimal_zoom,
            "zoom": zoom.level,
            "in_view": t.in_view,
            "leaf_area_mm2": t.leaf_area_m2 * 1e6,
        }

    return truth


def _close(journal: Journal, outcome: NightOutcome) -> None:
    progress, run = outcome.progress, outcome.run
    if progress.stopped:
        journal.append("stopped", run.id, reason=progress.stopped, message=progress.message)
        log.warning("night %s: stopped (%s): %s", outcome.night, progress.stopped, progress.message)
        return
    failed = [r.plant.id for r in outcome.results if r.status == "failed"]
    journal.append(
        "finished", run.id, images=len(outcome.results) - len(failed) + len(outcome.already_done), failed=failed
    )
    log.info(
        "night %s: run %s finished, %d plant(s) imaged now, %d earlier, %d failed",
        outcome.night,
        run.id,
        len(outcome.results) - len(failed),
        len(outcome.already_done),
        len(failed),
    )
