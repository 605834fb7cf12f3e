"""The real-rig path end to end: a site config naming the GRBL gimbal (served
by the GRBL emulator on a real pty) and the OpenCV camera (reading a real video
file), through `selfcam rig check` and `selfcam night`."""

from __future__ import annotations

import csv

import pytest

from scheduler.cli import main

pytestmark = pytest.mark.timeout(90)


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
    out = capsys.readouterr().out
    line = next(n for n, text in enumerate(site.read_text().splitlines(), start=1) if text.startswith("calibration"))
    assert f"PROBLEM: {site}:{line}: [site] calibration = '': no calibration: run `selfcam calibrate --site" in out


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
