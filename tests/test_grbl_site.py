"""GRBL from the site config: [gimbal.settings] checked and written at connect,
and `selfcam rig check` naming every problem as a line of the site file,
comparing GRBL's own `$$` with the site's limits (emulated GRBL on a real pty,
OpenCV reading a real video file)."""

from __future__ import annotations

import logging

import pytest

from rig.calibration.model import Calibration
from rig.sim.grbl import GrblEmulator
from scheduler.cli import main
from tests.conftest import REAL_SITE, write_video

pytestmark = pytest.mark.timeout(90)

RIG = {110: 1800, 111: 1200, 120: 60, 121: 40}


def write_site(tmp_path, emulator: GrblEmulator, gimbal_lines: str = "", settings: str = ""):
    write_video(tmp_path / "bench.avi")
    Calibration.ideal(320, 180, 800.0, rig_id="uno-grbl-1").save(tmp_path / "cal.json")
    text = REAL_SITE.format(port=emulator.port, video=tmp_path / "bench.avi", calibration="cal.json")
    text = text.replace("tilt_max = 10.0\n", "tilt_max = 10.0\n" + gimbal_lines)
    site = tmp_path / "site.toml"
    site.write_text(text + (f"\n[gimbal.settings]\n{settings}" if settings else ""))
    return site


def line_of(site, text: str) -> int:
    return next(n for n, line in enumerate(site.read_text().splitlines(), start=1) if line.startswith(text))


def test_gimbal_settings_are_written_to_grbl_where_they_differ_and_logged(tmp_path, capsys, caplog):
    with GrblEmulator(tmp_path / "tty", speedup=50, boot_delay=0.2, settings=RIG) as emu:
        site = write_site(tmp_path, emu, settings='110 = 1500\n"$121" = 30\n1 = 255\n')
        with caplog.at_level(logging.INFO, logger="rig.gimbals.grbl"):
            assert main(["rig", "check", "--site", str(site)]) == 0
        assert (emu.settings[110], emu.settings[121], emu.settings[1]) == (1500, 30, 255)
        assert emu.lines.count("$110=1500") == 1 and not any(line.startswith("$111=") for line in emu.lines)
        assert "GRBL setting $110 set to 1500" in caplog.text
        assert main(["rig", "check", "--site", str(site)]) == 0
        assert emu.lines.count("$110=1500") == 1  # already so: not written again


def test_bad_gimbal_settings_are_every_one_named_with_file_line_key_value_and_what_is_allowed(tmp_path, capsys):
    with GrblEmulator(tmp_path / "tty", speedup=50, boot_delay=0.2, settings=RIG) as emu:
        site = write_site(
            tmp_path, emu, settings="110 = 200000\n13 = 1\n100 = 250\n55 = 1\nspeed = 3\n23 = true\n0 = 2\n20 = 1\n"
        )
        assert main(["rig", "check", "--site", str(site)]) == 2
    err = capsys.readouterr().err.splitlines()
    expected = [
        (110, "above GRBL's 30000"),
        (13, "must be 0"),
        (100, "follows the site's pan_step_deg"),
        (55, "not a GRBL 1.1 setting"),
        ("speed", "keys are GRBL setting numbers"),
        (23, "must be a number"),
        (0, "from 3 to 255"),
        (20, "needs homing = true"),
    ]
    for key, why in expected:
        located = [e for e in err if f"{site}:" in e and "[gimbal.settings]" in e and f"{key} = " in e]
        assert any(why in e for e in located), (key, why, err)
    assert f"{site}:{line_of(site, '110 =')}: [gimbal.settings] 110 = 200000:" in "\n".join(err)


def test_rig_check_names_each_place_grbls_own_limits_contradict_the_site_and_the_fix(tmp_path, capsys):
    settings = {**RIG, 22: 1, 20: 1, 25: 3000, 130: 115, 131: 110}
    with GrblEmulator(
        tmp_path / "tty", speedup=50, boot_delay=0.2, settings=settings, head=(0.0, -20.0), limit_switches=(95.0, 25.0)
    ) as emu:
        emu.coordinate_systems[0] = [-95.0, -25.0, 0.0]  # G54 in EEPROM: homed, the head reads pan 94, tilt 24
        site = write_site(tmp_path, emu, gimbal_lines="homing = true\n")
        assert main(["rig", "check", "--site", str(site)]) == 1
    out = capsys.readouterr().out
    # GRBL allows pan -20..95 and tilt -85..25; the site asks for pan -60..60 and tilt -60..10.
    assert (
        f"PROBLEM: {site}:{line_of(site, 'pan_min')}: [gimbal] pan_min = -60.0: GRBL's soft limits ($20=1) "
        "stop pan at -20.000°"
    ) in out
    assert "send $130=155.000" in out and "1 problem(s)" in out


def test_rig_check_turns_a_failing_connect_into_a_located_problem(tmp_path, capsys):
    with GrblEmulator(tmp_path / "tty", speedup=200, boot_delay=0.2, settings={**RIG, 22: 1, 25: 3000}) as emu:
        site = write_site(tmp_path, emu, gimbal_lines="homing = true\n")  # no switches: homing fails
        assert main(["rig", "check", "--site", str(site)]) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    assert (
        f"PROBLEM: {site}:{line_of(site, 'port')}: [gimbal] port = '{emu.port}': GrblAlarm: GRBL ALARM:9"
        in captured.out
    )
