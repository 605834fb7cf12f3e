"""The real-rig path end to end: a site config naming the GRBL gimbal (served
by the GRBL emulator on a real pty) and the OpenCV camera (reading a real video
file), through `selfcam rig check` and `selfcam night`."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from rig.calibration.model import Calibration
from rig.sim.grbl_emulator import GrblEmulator
from scheduler.cli import main

pytestmark = pytest.mark.timeout(90)

SITE = """
[site]
name = "bench-2"
rig_id = "uno-grbl-1"
timezone = "UTC"
roster = "roster.toml"
output = "captures"
calibration = "{calibration}"

[gimbal]
backend = "grbl"
port = "{port}"
pan_min = -60.0
pan_max = 60.0
tilt_min = -60.0
tilt_max = 10.0

[camera]
backend = "opencv"
source = "{video}"
width = 320
height = 180

[policy]
max_steps = 3
"""

ROSTER = """
[[plant]]
id = "P1"
name = "one"
pan = 5.0
tilt = -20.0
zoom = 0

[[plant]]
id = "P2"
name = "two"
pan = -5.0
tilt = -25.0
zoom = 2
"""


def write_video(path, frames: int = 20) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 180))
    for i in range(frames):
        frame = np.full((180, 320, 3), (110, 120, 140), np.uint8)
        cv2.circle(frame, (170 + i % 3, 95), 30, (40, 170, 60), -1)
        writer.write(frame)
    writer.release()


@pytest.fixture
def real_site(tmp_path):
    with GrblEmulator(tmp_path / "ttyGRBL", speedup=50, boot_delay=0.2,
                      settings={110: 1800, 111: 1200, 120: 60, 121: 40}) as emulator:
        write_video(tmp_path / "bench.avi")
        Calibration.ideal(320, 180, 800.0, rig_id="uno-grbl-1").save(tmp_path / "cal.json")
        site = tmp_path / "site.toml"
        site.write_text(SITE.format(port=emulator.port, video=tmp_path / "bench.avi", calibration="cal.json"))
        (tmp_path / "roster.toml").write_text(ROSTER)
        yield site, emulator


def test_rig_check_reports_firmware_position_frame_and_calibration(real_site, capsys):
    site, _ = real_site
    assert main(["rig", "check", "--site", str(site)]) == 0
    out = capsys.readouterr().out
    assert "backend=GrblGimbal" in out and "1.1" in out
    assert "test frame: 320×180" in out and "calibration: uno-grbl-1@" in out and "all well" in out


def test_rig_check_says_what_is_missing(real_site, capsys):
    site, _ = real_site
    site.write_text(site.read_text().replace('calibration = "cal.json"', 'calibration = ""'))
    assert main(["rig", "check", "--site", str(site)]) == 1
    assert "PROBLEM: no calibration: run `selfcam calibrate --site" in capsys.readouterr().out


def test_a_wrong_port_is_bad_input(real_site, capsys):
    site, emulator = real_site
    site.write_text(site.read_text().replace(str(emulator.port), "/dev/ttyNOPE0"))
    assert main(["rig", "check", "--site", str(site)]) == 2
    assert "/dev/ttyNOPE0" in capsys.readouterr().err


def test_a_night_on_the_real_backends(real_site):
    site, emulator = real_site
    assert main(["night", "--site", str(site), "--quiet"]) == 0
    rows = list(csv.DictReader(open(site.parent / "captures" / "manifest.csv")))
    assert [r["plant_id"] for r in rows] == ["P1", "P2"]
    assert all(r["status"] in ("converged", "not_converged") and r["image"] for r in rows)
    assert all((site.parent / "captures" / r["image"]).exists() for r in rows)
    assert rows[0]["calibration_id"].startswith("uno-grbl-1@")
    assert any(line.startswith("G1") for line in emulator.lines)  # the head really moved
