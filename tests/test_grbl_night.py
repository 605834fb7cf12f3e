"""Whole nights on the GRBL driver: the scheduler's night code, the simulated
camera and bench, and the real driver over a pseudo-terminal against the GRBL
1.1h emulator (homed, GRBL's own soft limits on). A soft-limit alarm on one
plant costs the night about GRBL's 500 ms alarm delay; a board unplugged for
good stops the night with every plant recorded."""

from __future__ import annotations

import dataclasses
import datetime as dt
import time
from pathlib import Path

import pytest

from rig.gimbals.grbl import GrblGimbal
from rig.rig import Rig
from rig.sim.devices import SimCamera
from rig.sim.grbl import GrblEmulator
from scheduler.captures import CaptureStore
from scheduler.night import NightWatcher, PlantResult
from scheduler.rigs import build_rig
from scheduler.roster import load_roster
from scheduler.runner import NightHooks, NightOutcome, NightRequest, run_night
from scheduler.site import load_site
from tests.night_sites import shrink

pytestmark = pytest.mark.timeout(120)

SPEEDUP = 10.0
# GRBL's travel once homed (switches at pan 95, tilt 25, 1 deg pull-off): pan -20..95, tilt -85..25.
GRBL_SETTINGS = {110: 1800, 111: 1200, 120: 60, 121: 40, 22: 1, 20: 1, 25: 3000, 130: 115, 131: 110}
OUT_OF_GRBL_TRAVEL = '\n[[plant]]\nid = "Z0"\nname = "beyond GRBL\'s travel"\npan = -30.0\ntilt = -38.0\nzoom = 4\n'
FOURTH = '\n[[plant]]\nid = "C4"\nname = "fourth"\npan = 12.0\ntilt = -30.0\nzoom = 4\n'


def emulator(tmp_path: Path) -> GrblEmulator:
    """GRBL's delays (boot, alarm) take their real wall time; motion runs SPEEDUP times faster."""
    return GrblEmulator(
        tmp_path / "ttyGRBL",
        speedup=SPEEDUP,
        boot_delay=0.5 * SPEEDUP,
        alarm_delay=0.5 * SPEEDUP,
        settings=GRBL_SETTINGS,
        head=(0.0, -20.0),
        limit_switches=(95.0, 25.0),
    )


def grbl_rigs(emu: GrblEmulator, **driver) -> NightHooks:
    """The simulated rig with its gimbal swapped for the GRBL driver on ``emu``."""

    def build(site, roster, day):
        built = build_rig(site, roster, day)
        rig, camera = built.rig, built.rig.camera
        gimbal = GrblGimbal(
            emu.port,
            limits=site.limits,
            steps=site.steps,
            homing=True,
            homed_position=(94.0, 24.0),
            status_interval=0.05,
            **driver,
        )
        camera = SimCamera(
            camera.world, gimbal, rig.zoom, rig.clock, camera.width, camera.height, day=camera.day, seed=camera.seed
        )
        return dataclasses.replace(built, rig=Rig(camera, gimbal, rig.zoom, rig.clock))

    return NightHooks(build_rig=build)


def night(site_path: Path, hooks: NightHooks, watcher: NightWatcher = NightWatcher()) -> tuple[NightOutcome, float]:
    site = load_site(site_path)
    roster = load_roster(site.roster_path, site.limits)
    started = time.monotonic()
    outcome = run_night(NightRequest(site, roster, dt.date(2026, 12, 8), 7), watcher=watcher, hooks=hooks)
    return outcome, time.monotonic() - started


def with_plants(site_path: Path, before: str = "", after: str = "") -> Path:
    roster = site_path.parent / "roster.toml"
    roster.write_text(before + roster.read_text() + after)
    return shrink(site_path)


def rows(site_path: Path) -> dict[str, dict]:
    return {row["plant_id"]: row for row in CaptureStore(site_path.parent / "captures").rows()}


class Timed(NightWatcher):
    """When each plant was done, in wall seconds."""

    def __init__(self):
        self.done: dict[str, float] = {}

    def plant_done(self, result: PlantResult) -> None:
        self.done[result.plant.id] = time.monotonic()


def test_a_soft_limit_alarm_on_one_plant_costs_the_night_seconds_not_the_other_plants(sim_site):
    with_plants(sim_site, after=OUT_OF_GRBL_TRAVEL)
    watcher = Timed()
    with emulator(sim_site.parent) as emu:
        outcome, night_s = night(sim_site, grbl_rigs(emu), watcher)
    by_plant = rows(sim_site)
    assert by_plant["Z0"]["status"] == "failed" and "ALARM:2" in by_plant["Z0"]["error"]
    assert "GrblSoftLimit" in by_plant["Z0"]["error"] and "tries)" not in by_plant["Z0"]["error"]  # not retried
    assert all(by_plant[p]["image"] for p in ("A1", "A2", "B3"))  # every other plant imaged
    assert not outcome.progress.stopped
    overhead = watcher.done["Z0"] - watcher.done["B3"]  # what the night spent on the plant GRBL refused
    print(
        f"\nnight of 3 plants and one beyond GRBL's travel: {night_s:.1f} s, of which the alarmed plant "
        f"{overhead:.2f} s"
    )
    assert overhead < 10.0  # the target is 30 s; GRBL's 500 ms alarm delay and one reset take about 1 s


@pytest.mark.parametrize(
    "reconnect_timeout", [1.0, pytest.param(20.0, marks=pytest.mark.slow, id="the-driver's-default-20s")]
)
def test_a_board_unplugged_for_good_stops_the_night_with_every_plant_recorded(sim_site, reconnect_timeout):
    with_plants(sim_site, after=FOURTH)

    class UnplugAfterFirst(NightWatcher):
        def plant_done(self, result: PlantResult) -> None:
            if result.plant.id == "A1":
                emu.unplug()
                self.unplugged = time.monotonic()

    watcher = UnplugAfterFirst()
    with emulator(sim_site.parent) as emu:
        outcome, _ = night(sim_site, grbl_rigs(emu, reconnect_timeout=reconnect_timeout), watcher)
        stopped_after = time.monotonic() - watcher.unplugged
    by_plant = rows(sim_site)
    assert outcome.progress.stopped == "devices" and "the gimbal is gone" in outcome.progress.message
    assert sorted(by_plant) == ["A1", "A2", "B3", "C4"] and by_plant["A1"]["image"]
    assert all(by_plant[p]["status"] == "failed" for p in ("A2", "B3", "C4"))
    assert "GimbalGone" in by_plant["A2"]["error"] and "GimbalGone" in by_plant["B3"]["error"]
    assert by_plant["C4"]["error"].startswith("not tried: the night stopped: the gimbal is gone")
    print(
        f"\nboard unplugged for good, reconnect_timeout {reconnect_timeout:g} s: night stopped "
        f"{stopped_after:.1f} s later"
    )
    assert stopped_after < 60.0 and stopped_after < 2 * reconnect_timeout + 10.0
