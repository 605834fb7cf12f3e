"""The lamp for night imaging: GRBL's coolant output (M8/M9) on the GRBL 1.1h
emulator over a real pty, a serial relay on a real pty, and the simulated
lamp that leaves the simulated bench dark while it is off. The lamp is on
before the first frame by its settle time, off within 5 s of the last plant,
off again at the service's start after a SIGKILL'd night; a lamp that stays
dark stops the night with every plant recorded. (The sketch's lamp output
under simavr is tested in tests/test_sketch_gimbal.py.)"""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.cameras.opencv import OpenCVCamera
from rig.gimbals.grbl import GrblGimbal
from rig.lights import SerialRelay
from rig.sim.devices import DARK_GAIN
from scheduler.cli import main
from scheduler.lighting import lamp_off_at_start
from scheduler.locks import RIG_LOCK, exclusive
from scheduler.rigs import build_rig
from scheduler.roster import load_roster
from scheduler.runner import NightHooks, NightRequest, run_night, state_dir
from scheduler.site import load_site
from tests.conftest import REPO  # real_site (conftest): the GRBL emulator and an OpenCV video camera
from tests.night_sites import shrink

pytestmark = pytest.mark.timeout(120)

GIMBAL_LAMP = '\n[lights]\nswitch = "gimbal"\nsettle_s = {settle}\n'


def with_lights(site_path: Path, table: str) -> Path:
    site_path.write_text(site_path.read_text() + table)
    return site_path


def test_grbl_lamp_is_the_coolant_output_and_comes_back_after_a_power_cut(tmp_path):
    from rig.sim.grbl import GrblEmulator

    with GrblEmulator(tmp_path / "ttyGRBL", speedup=50, boot_delay=0.2) as emulator:
        gimbal = GrblGimbal(emulator.port, reconnect_timeout=5.0)
        try:
            gimbal.switch_lamp(True)
            assert emulator.coolant and "M8" in emulator.lines
            emulator.unplug(power_loss=True)  # GRBL comes back with its outputs off
            emulator.plug_in()
            gimbal.position()  # reconnects, and puts the lamp back on
            assert emulator.coolant, "after a reset the driver switches the lamp on again"
            gimbal.switch_lamp(False)
            assert not emulator.coolant
        finally:
            gimbal.close()


def test_a_night_lights_the_bench_before_its_first_frame_and_darkens_it_after(real_site, monkeypatch):
    site_path, emulator = real_site
    with_lights(site_path, GIMBAL_LAMP.format(settle=0.8))
    frames: list[float] = []
    grab = OpenCVCamera.grab

    def timed_grab(self, not_before=None):  # only watches: the real grab runs
        frame = grab(self, not_before)
        frames.append(time.monotonic())
        return frame

    monkeypatch.setattr(OpenCVCamera, "grab", timed_grab)
    assert main(["night", "--site", str(site_path), "--date", "2026-12-08", "--quiet"]) in (0, 1)
    (on_at, on), (off_at, off) = emulator.coolant_changes
    assert on and not off and not emulator.coolant
    assert 0.8 <= frames[0] - on_at <= 0.8 + 1.0, "the first frame comes the settle time after the lamp"
    assert off_at - frames[-1] <= 5.0, "the lamp goes off within 5 s of the last frame"


def test_a_killed_night_leaves_the_lamp_on_until_the_service_starts(real_site):
    site_path, emulator = real_site
    with_lights(site_path, GIMBAL_LAMP.format(settle=30))  # long enough to be killed while lit
    night = subprocess.Popen(
        [sys.executable, "-m", "scheduler.cli", "night", "--site", str(site_path), "--quiet"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while not emulator.coolant and time.monotonic() < deadline:
        time.sleep(0.05)
    assert emulator.coolant, "the night switched the lamp on"
    night.send_signal(signal.SIGKILL)
    night.wait(timeout=10)
    assert emulator.coolant, "SIGKILL leaves no chance to switch it off"
    site = load_site(site_path)
    lamp_off_at_start(site, state_dir(site))
    assert not emulator.coolant, "the next start switches it off"


def test_the_lamp_is_left_alone_at_start_while_a_night_holds_the_rig(real_site):
    site_path, emulator = real_site
    with_lights(site_path, GIMBAL_LAMP.format(settle=0.1))
    assert main(["rig", "lights", "on", "--site", str(site_path)]) == 0
    assert emulator.coolant
    site = load_site(site_path)
    with exclusive(state_dir(site) / RIG_LOCK, "a night"):
        lamp_off_at_start(site, state_dir(site))
        assert emulator.coolant
        assert main(["rig", "lights", "off", "--site", str(site_path)]) == 1, "refused while the rig is busy"
    assert main(["rig", "lights", "off", "--site", str(site_path)]) == 0
    assert not emulator.coolant


def test_a_serial_relay_gets_its_bytes(sim_site):
    master, slave = os.openpty()
    try:
        with_lights(
            shrink(sim_site),
            f'\n[lights]\nswitch = "relay"\nrelay_port = "{os.ttyname(slave)}"\n'
            'relay_on = "A0 01 01 A2"\nrelay_off = "A0 01 00 A1"\nsettle_s = 0.5\n',
        )
        assert main(["night", "--site", str(sim_site), "--day", "2", "--quiet"]) in (0, 1)
        assert os.read(master, 64) == bytes.fromhex("A00101A2A00100A1"), "on before the night, off after it"
    finally:
        os.close(master)
        os.close(slave)


def test_a_relay_port_that_is_not_there_is_bad_input(sim_site, capsys):
    with_lights(shrink(sim_site), '\n[lights]\nswitch = "relay"\nrelay_port = "/nonexistent/ttyUSB9"\n')
    assert main(["night", "--site", str(sim_site), "--day", "2", "--quiet"]) == 2
    assert "lights: relay_port = '/nonexistent/ttyUSB9': cannot open the relay's port" in capsys.readouterr().err


def simulated_night(site_path: Path, lamp_works: bool = True):
    site = load_site(site_path)
    roster = load_roster(site.roster_path, site.limits)
    lamps = []

    def build(site, roster, day):
        built = build_rig(site, roster, day)
        built.rig.gimbal.lamp.working = lamp_works
        lamps.append(built.rig.gimbal.lamp)
        return built

    outcome = run_night(NightRequest(site, roster, dt.date(2026, 12, 4), 3), hooks=NightHooks(build_rig=build))
    return outcome, lamps[0]


def test_the_simulated_bench_is_dark_until_its_lamp_is_on(sim_site):
    with_lights(shrink(sim_site), GIMBAL_LAMP.format(settle=1.0))
    site = load_site(sim_site)
    built = build_rig(site, load_roster(site.roster_path, site.limits), 3)
    try:
        dark = built.rig.frame().mean()
        built.lights.switch(True)
        lit = built.rig.frame().mean()
    finally:
        built.close()
    assert dark < lit * DARK_GAIN * 1.5 and dark < 20 <= lit


def test_a_simulated_night_with_its_lamp_images_every_plant_and_ends_dark(sim_site):
    with_lights(shrink(sim_site), GIMBAL_LAMP.format(settle=1.0))
    outcome, lamp = simulated_night(sim_site)
    assert not outcome.progress.stopped and all(r.image for r in outcome.results)
    assert not lamp.on


def test_a_lamp_that_stays_dark_stops_the_night_with_every_plant_recorded(sim_site):
    with_lights(shrink(sim_site), GIMBAL_LAMP.format(settle=1.0) + "retry_settle_s = 5.0\n")
    outcome, lamp = simulated_night(sim_site, lamp_works=False)
    assert outcome.progress.stopped == "lights"
    assert "too dark" in outcome.progress.message and "check the lamp" in outcome.progress.message
    assert [r.status for r in outcome.results] == ["failed"] * 3
    assert all(r.error.startswith("not tried: the night stopped") for r in outcome.results)
    assert not lamp.on, "switched off even when it never lit"


def test_bad_lights_settings_name_their_keys(sim_site):
    from validation.problems import BadInput

    with_lights(sim_site, '\n[lights]\nswitch = "lamp"\nsettle_s = -1\nrelay_on = "zz"\n')
    with pytest.raises(BadInput) as error:
        load_site(sim_site)
    text = "\n".join(str(p) for p in error.value.problems)
    assert "[lights] switch = 'lamp': must be one of: none, gimbal, relay" in text
    assert "[lights] settle_s = -1: must be in 0..600" in text
    assert "[lights] relay_on = 'zz': must be bytes in hexadecimal" in text


def test_serial_relay_refuses_a_port_that_cannot_open():
    from validation.problems import BadInput

    with pytest.raises(BadInput, match="relay_port"):
        SerialRelay("/nonexistent/ttyUSB9", b"\x01", b"\x00")
