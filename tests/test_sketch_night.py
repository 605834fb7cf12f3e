"""A whole night on the project's sketch (simavr) whose board is unplugged for
good: the night stops with every plant recorded, as on GRBL."""

from __future__ import annotations

import dataclasses
import time

import pytest

from rig.gimbals.sketch import SketchGimbal
from rig.rig import Rig
from rig.sim.devices import SimCamera
from scheduler.night import NightWatcher, PlantResult
from scheduler.rigs import build_rig
from scheduler.runner import NightHooks
from tests.test_grbl_night import FOURTH, night, rows, with_plants
from tests.test_sketch_gimbal import FAST, SimBoard, build  # noqa: F401 (build: the firmware fixture)

pytestmark = pytest.mark.timeout(120)


def sketch_rigs(board: SimBoard, reconnect_timeout: float) -> NightHooks:
    """The simulated rig with its gimbal swapped for the sketch driver on ``board``."""

    def build_with_sketch(site, roster, day):
        built = build_rig(site, roster, day)
        rig, camera = built.rig, built.rig.camera
        gimbal = SketchGimbal(board.port, site.limits, site.steps, profile=FAST, reconnect_timeout=reconnect_timeout)
        camera = SimCamera(
            camera.world, gimbal, rig.zoom, rig.clock, camera.width, camera.height, day=camera.day, seed=camera.seed
        )
        return dataclasses.replace(built, rig=Rig(camera, gimbal, rig.zoom, rig.clock))

    return NightHooks(build_rig=build_with_sketch)


def test_a_sketch_board_unplugged_for_good_stops_the_night_with_every_plant_recorded(build, sim_site):  # noqa: F811
    with_plants(sim_site, after=FOURTH)
    board = SimBoard(build, sim_site.parent / "ttyGIMBAL")

    class UnplugAfterFirst(NightWatcher):
        def plant_done(self, result: PlantResult) -> None:
            if result.plant.id == "A1":
                board.close()  # the board and its port are gone
                self.unplugged = time.monotonic()

    watcher = UnplugAfterFirst()
    outcome, _ = night(sim_site, sketch_rigs(board, reconnect_timeout=1.0), watcher)
    stopped_after = time.monotonic() - watcher.unplugged
    by_plant = rows(sim_site)
    assert outcome.progress.stopped == "devices" and "the gimbal is gone" in outcome.progress.message
    assert sorted(by_plant) == ["A1", "A2", "B3", "C4"] and by_plant["A1"]["image"]
    assert "GimbalGone" in by_plant["A2"]["error"] and "GimbalGone" in by_plant["B3"]["error"]
    assert by_plant["C4"]["error"].startswith("not tried: the night stopped: the gimbal is gone")
    assert stopped_after < 10.0
