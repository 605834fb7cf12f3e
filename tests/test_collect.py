"""The capture program (selfcam_data/collect.py, `selfcam collect`) on the simulated rig:
the truth operator and the jog-key operator, labels against the truth, retries
when a label cannot be measured, and the data set checks."""

from __future__ import annotations

import io
import math
import os
import termios
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.offsets import estimate_offset
from scheduler.cli import main
from scheduler.rigs import build_rig
from scheduler.roster import load_roster
from scheduler.site import load_site
from selfcam_data.check import check_dataset
from selfcam_data.collect import (
    CollectionAborted,
    CollectSettings,
    ObjectInfo,
    OffsetBounds,
    SiftLabeller,
    collect_object,
)
from selfcam_data.collect_ui import LineKeys, TerminalKeys, TerminalOperator, keys_from
from selfcam_data.labels import read_labels, write_labels
from selfcam_data.layout import Layout, mask_name
from selfcam_data.synth import SimOperator, SimWitness

SUBJECT = "A1"


@pytest.fixture
def built(sim_site):
    site = load_site(sim_site)
    built = build_rig(site, load_roster(site.roster_path, site.limits), day=3)
    yield built
    built.rig.close()


def collect(built, root: Path, settings: CollectSettings, operator=None, labeller=None, store_size=None):
    camera = built.rig.camera
    return collect_object(
        built.rig,
        operator or SimOperator(camera.world, camera.day),
        ObjectInfo(SUBJECT, "bench", "train", True, "sim"),
        settings,
        Layout(root, store_size),
        np.random.default_rng(1),
        labeller=labeller,
        camera_matrix=built.calibration.camera_matrix(*camera.resolution),
        witness=SimWitness(camera, SUBJECT),
    )


def test_truth_operator_collects_labels_that_agree_with_the_simulator(built, tmp_path):
    subject = built.rig.camera.world.subject(SUBJECT)
    angle_before = subject.angle
    result = collect(built, tmp_path, CollectSettings(offsets=3, angles=2), store_size=(320, 180))
    assert result.complete and len(result.rows) == 8
    assert subject.angle == pytest.approx(angle_before + math.pi)  # turned halfway between the angles
    centred = [r for r in result.rows if not r.centred_image]
    assert [r.image for r in centred] == ["images/bench/A1_0_0.png", "images/bench/A1_1_0.png"]
    assert all((r.x_px, r.y_px, r.dx, r.dy) == (0, 0, 0, 0) for r in centred)
    # The truth operator centres to the gimbal's step (0.107°): within a few pixels.
    assert all(abs(r.true_dx) < 0.02 and abs(r.true_dy) < 0.02 for r in centred)
    offsets = [r for r in result.rows if r.centred_image]
    assert {r.zoom for r in result.rows} == {centred[0].zoom}  # inherited from the centred image
    for row in offsets:
        assert row.centred_image == row.image[:-5] + "0.png"
        assert abs(row.dx - row.true_dx) < 0.03 and abs(row.dy - row.true_dy) < 0.03, row
        assert row.x_px == pytest.approx(row.dx * 160) and row.inliers >= 12
    assert max(max(abs(r.dx), abs(r.dy)) for r in offsets) > 0.2  # the offsets really move
    image = cv2.imread(str(tmp_path / offsets[0].image))
    mask = cv2.imread(str(tmp_path / mask_name(offsets[0].image)), cv2.IMREAD_UNCHANGED)
    assert image.shape == (180, 320, 3) and mask.shape == (180, 320)
    assert set(np.unique(mask)) <= {0, 255} and mask.any()


def blanking(times: int):
    """The real labeller, shown a featureless grey frame for the first ``times`` offsets."""
    labeller, calls = SiftLabeller(), []

    def label(centred: np.ndarray, offset: np.ndarray):
        calls.append(1)
        return labeller(centred, np.full_like(offset, 128) if len(calls) <= times else offset)

    return label


def test_an_offset_that_cannot_be_labelled_is_reported_and_replaced(built, tmp_path):
    result = collect(built, tmp_path, CollectSettings(offsets=2, angles=1, attempts=3), labeller=blanking(2))
    assert result.complete and len(result.rows) == 3 and result.failed_attempts == 2
    assert len(result.problems) == 2
    assert all("A1_0_1.png" in str(p) and "too few features" in str(p) for p in result.problems)
    assert not list((tmp_path / "images").rglob("*_3.png"))  # no image without a row


def test_an_angle_stops_when_no_offset_can_be_labelled(built, tmp_path):
    result = collect(built, tmp_path, CollectSettings(offsets=3, angles=1, attempts=2), labeller=blanking(99))
    assert not result.complete
    assert [r.image for r in result.rows] == ["images/bench/A1_0_0.png"]  # only the centred image
    assert result.failed_attempts == 2
    assert "stopped with 0 of 3 offset images" in str(result.problems[-1])


def test_fixed_bounds_keep_offsets_inside_them(built, tmp_path):
    seen = []

    def recording(centred, offset):
        seen.append(built.rig.pose())
        return SiftLabeller()(centred, offset)

    settings = CollectSettings(offsets=4, angles=1, bounds=OffsetBounds(pan=1.5, tilt=1.0))
    assert collect(built, tmp_path, settings, labeller=recording).complete
    centre = built.rig.pose()  # the rig returns to the centred pose
    assert len(seen) == 4
    for pose in seen:
        assert abs(pose.pan - centre.pan) <= 1.5 + 0.06 and abs(pose.tilt - centre.tilt) <= 1.0 + 0.03


def test_bounds_from_the_camera_matrix_reach_the_same_share_of_the_frame():
    K = np.array([[1600.0, 0, 320], [0, 1600.0, 180], [0, 0, 1]])
    pan, tilt = OffsetBounds(reach=0.9).resolve(K, 640, 360, centred_tilt=0.0)
    assert pan == pytest.approx(math.degrees(math.atan(0.9 * 320 / 1600)))
    assert tilt == pytest.approx(math.degrees(math.atan(0.9 * 180 / 1600)))
    steep, _ = OffsetBounds(reach=0.9).resolve(K, 640, 360, centred_tilt=-60.0)
    assert steep == pytest.approx(2 * pan)  # a tilted camera sees pans shortened by cos(tilt)
    assert OffsetBounds(pan=3.0, tilt=2.0).resolve(None, 640, 360, 0.0) == (3.0, 2.0)


def test_jog_keys_move_the_rig_pick_the_zoom_and_refresh_the_preview(built, tmp_path):
    rig = built.rig
    rig.move_to(-15.0, -38.0, 0)
    start = rig.pose()
    said = []
    keys = LineKeys(io.StringIO("right\nd\n+\nup\nz\nz\nz\nx\nbogus\n\n"))
    operator = TerminalOperator(keys, tmp_path / "preview.png", say=said.append, step=0.5)
    centring = operator.centre(rig, SUBJECT)
    # right and d move 0.5° each, + makes the step 1°, up tilts by it; z z z x leaves zoom 2
    assert centring.pan == pytest.approx(start.pan + 1.0, abs=0.11)  # two moves, each to the nearest 0.107° step
    assert centring.tilt == pytest.approx(start.tilt + 1.0, abs=0.03)
    assert centring.zoom == 2 and rig.pose().zoom == 0
    assert any("unknown key 'bogus'" in line for line in said)
    preview = cv2.imread(str(tmp_path / "preview.png"))
    assert preview.shape == (360, 640, 3)
    # outside the zoom-2 window (10 % crop) is dimmed
    assert preview[100:260, 612:].mean() < 0.6 * rig.frame()[100:260, 612:].mean()


def test_jog_keys_report_limits_and_quit(built, tmp_path):
    rig = built.rig
    rig.move_to(59.9, -38.0, 0)  # the test site's pan_max is 60°
    said = []
    operator = TerminalOperator(LineKeys(io.StringIO("right\nq\n")), tmp_path / "p.png", say=said.append)
    with pytest.raises(CollectionAborted):
        operator.centre(rig, SUBJECT)
    assert any("not moved" in line and "soft limits" in line for line in said)
    with pytest.raises(CollectionAborted, match="ended"):
        TerminalOperator(LineKeys(io.StringIO("")), tmp_path / "p.png", say=said.append).centre(rig, SUBJECT)


def test_collect_command_on_the_simulated_rig(sim_site, tmp_path, capsys):
    out = tmp_path / "set"
    args = [
        "collect",
        "--site",
        str(sim_site),
        "--object",
        SUBJECT,
        "--out",
        str(out),
        "--offsets",
        "1",
        "--width",
        "320",
        "--height",
        "180",
    ]
    assert main(args) == 0
    rows = read_labels(out / "labels.csv")
    assert len(rows) == 4 and {r.source for r in rows} == {"sim"} and all(r.is_plant for r in rows)
    assert {(r.width, r.height) for r in rows} == {(320, 180)}
    assert check_dataset(out) == []
    assert main(args) == 2
    assert "already collected" in capsys.readouterr().err
    assert main(args[:4] + ["Z9"] + args[5:]) == 2
    assert "no such subject" in capsys.readouterr().err


def test_collect_command_with_keys_from_a_script(sim_site, tmp_path, monkeypatch, capsys):
    # Angle 0: zoom the preview in twice and accept; Enter once the object is turned; angle 1: accept.
    monkeypatch.setattr("sys.stdin", io.StringIO("z\nz\n\n\n\n"))
    out = tmp_path / "keys"
    code = main(
        [
            "collect",
            "--site",
            str(sim_site),
            "--object",
            "B3",
            "--out",
            str(out),
            "--offsets",
            "1",
            "--operator",
            "keys",
            "--scene",
            "bench-2",
        ]
    )
    assert code == 0, capsys.readouterr().err
    rows = read_labels(out / "labels.csv")
    assert [r.zoom for r in rows] == [2, 2, 2, 2]
    assert (out / "preview.png").exists()
    assert "turn B3 by 180°" in capsys.readouterr().err


def test_check_dataset_names_orphans_missing_files_and_split_leaks(built, tmp_path):
    result = collect(built, tmp_path, CollectSettings(offsets=2, angles=1))
    centred, first, second = result.rows
    write_labels(
        tmp_path / "labels.csv", [first, replace(second, subset="val"), replace(centred, image="images/bench/gone.png")]
    )
    problems = [str(p) for p in check_dataset(tmp_path)]
    assert any(":2: centred_image" in p and "no centred partner" in p for p in problems)
    assert any(":4: image = 'images/bench/gone.png': the image file is missing" in p for p in problems)
    assert any("object_id = 'A1': object is in several subsets (train, val)" in p for p in problems)


def test_terminal_keys_read_single_presses_and_arrows_from_a_real_terminal():
    master, slave = os.openpty()
    with os.fdopen(slave, "r") as terminal:
        before = termios.tcgetattr(slave)
        with keys_from(terminal) as keys:
            assert isinstance(keys, TerminalKeys)
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # no line buffering: keys come at once
            os.write(master, b"\x1b[Cz\x1b[A+\r")
            assert [keys.next_key() for _ in range(5)] == ["right", "z", "up", "+", "enter"]
        assert termios.tcgetattr(slave) == before  # the terminal is given back as it was
    os.close(master)


@pytest.mark.timeout(90)
def test_collect_command_on_a_real_rig_grbl_and_a_camera(tmp_path, monkeypatch, capsys):
    """The real-rig path: GRBL gimbal (the emulator on a real pty) and an OpenCV
    camera reading a video of a textured scene that drifts; keys from a script."""
    from skimage.data import astronaut

    from rig.calibration.model import Calibration
    from rig.sim.grbl import GrblEmulator
    from tests.conftest import REAL_ROSTER as ROSTER
    from tests.conftest import REAL_SITE as SITE

    scene = cv2.cvtColor(astronaut(), cv2.COLOR_RGB2BGR)
    writer = cv2.VideoWriter(str(tmp_path / "desk.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 180))
    for i in range(40):
        writer.write(cv2.resize(scene[100 + i : 400 + i, 50 + 2 * i : 450 + 2 * i], (320, 180)))
    writer.release()
    Calibration.ideal(320, 180, 800.0, rig_id="uno-grbl-1").save(tmp_path / "cal.json")
    with GrblEmulator(
        tmp_path / "ttyGRBL", speedup=50, boot_delay=0.2, settings={110: 1800, 111: 1200, 120: 60, 121: 40}
    ) as emulator:
        site = tmp_path / "site.toml"
        site.write_text(SITE.format(port=emulator.port, video=tmp_path / "desk.avi", calibration="cal.json"))
        (tmp_path / "roster.toml").write_text(ROSTER)
        monkeypatch.setattr("sys.stdin", io.StringIO("right\nz\n\n\n\n"))
        code = main(
            [
                "collect",
                "--site",
                str(site),
                "--object",
                "mug01",
                "--scene",
                "desk",
                "--out",
                str(tmp_path / "set"),
                "--offsets",
                "2",
                "--pan-bound",
                "3",
                "--tilt-bound",
                "2",
            ]
        )
    assert code == 0, capsys.readouterr().err
    rows = read_labels(tmp_path / "set" / "labels.csv")
    assert len(rows) == 6 and {r.source for r in rows} == {"rig"} and {r.zoom for r in rows} == {1}
    assert all(r.true_dx is None and r.matches >= 12 for r in rows if r.centred_image)
    assert not (tmp_path / "set" / "masks").exists()  # no simulator, no masks
    assert check_dataset(tmp_path / "set") == []


def test_the_caching_labeller_gives_what_estimate_offset_gives(built):
    rig = built.rig
    rig.move_to(-15.0, -38.0, 0)
    centred = rig.frame()
    labeller = SiftLabeller()
    for pan, tilt in ((-14.0, -38.5), (-16.2, -37.4)):
        rig.move_to(pan, tilt, 0)
        offset = rig.frame()
        cv2.setRNGSeed(0)  # FLANN's k-d trees draw from OpenCV's RNG
        cached = labeller(centred, offset)
        cv2.setRNGSeed(0)
        direct = estimate_offset(centred, offset)
        assert cached.ok and (cached.x_px, cached.y_px, cached.matches, cached.inliers) == (
            direct.x_px,
            direct.y_px,
            direct.matches,
            direct.inliers,
        )
