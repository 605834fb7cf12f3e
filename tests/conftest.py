"""Shared fixtures: a small simulated site (640×360 frames keep the suite fast)
and the path to ../shared/data, which tests skip without."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.calibration.model import Calibration
from rig.sim.grbl import GrblEmulator

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

SITE_TEMPLATE = """
[site]
name = "test-bench"
rig_id = "sim-test"
timezone = "Europe/London"
roster = "roster.toml"
output = "captures"

[gimbal]
backend = "sim"
pan_min = -60.0
pan_max = 60.0
tilt_min = -70.0
tilt_max = 10.0

[camera]
backend = "sim"
width = 640
height = 360

[sim]
seed = 7
planted = "2026-12-01"
focal_px = 1600.0
"""

ROSTER_TEMPLATE = """# three plants for the tests
[[plant]]
id = "A1"
name = "first"   # a comment that must survive edits
pan = -15.0
tilt = -38.0
zoom = 4

[[plant]]
id = "A2"
name = "second"
pan = -5.0
tilt = -38.0
zoom = 4
species = "Arabidopsis thaliana"

[[plant]]
id = "B3"
name = "third"
pan = 4.0
tilt = -27.0
zoom = 6
"""


def shared_data(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"needs ../shared/data/{name} beside the checkout (absent in a fresh clone)")
    return path


@pytest.fixture
def sim_site(tmp_path: Path) -> Path:
    """A site config and a 3-plant roster in a temporary folder; returns the site path."""
    (tmp_path / "site.toml").write_text(SITE_TEMPLATE)
    (tmp_path / "roster.toml").write_text(ROSTER_TEMPLATE)
    return tmp_path / "site.toml"


@pytest.fixture
def example_configs(tmp_path: Path) -> Path:
    """Copies of the shipped example site and roster."""
    for name in ("site.example.toml", "roster.example.toml"):
        shutil.copy(REPO / "configs" / name, tmp_path / name)
    return tmp_path / "site.example.toml"


# -- a real-rig site: the GRBL emulator on a pty and the OpenCV camera reading a video file --

REAL_SITE = """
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

REAL_ROSTER = """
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
    with GrblEmulator(
        tmp_path / "ttyGRBL", speedup=50, boot_delay=0.2, settings={110: 1800, 111: 1200, 120: 60, 121: 40}
    ) as emulator:
        write_video(tmp_path / "bench.avi")
        Calibration.ideal(320, 180, 800.0, rig_id="uno-grbl-1").save(tmp_path / "cal.json")
        site = tmp_path / "site.toml"
        site.write_text(REAL_SITE.format(port=emulator.port, video=tmp_path / "bench.avi", calibration="cal.json"))
        (tmp_path / "roster.toml").write_text(REAL_ROSTER)
        yield site, emulator
