"""Calibration (thesis 5.1): photos, the on-rig sweep, the JSON, and
the three pixel-offset → gimbal conversions."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.calibration import fit, geometry, recentring, sweep
from rig.calibration.model import Calibration, CalibrationMismatch
from rig.gimbals.base import StepSize
from scheduler.cli import main
from validation.problems import BadInput

REPO = Path(__file__).resolve().parents[1]
CHESSBOARDS = REPO / ".." / "shared" / "data" / "opencv-chessboard-left"
needs_chessboards = pytest.mark.skipif(
    not CHESSBOARDS.is_dir(), reason=f"the shared chessboard photos are not at {CHESSBOARDS}"
)
STEPS = StepSize()  # the thesis rig: 0.107° pan, 0.057° tilt
PATTERN = fit.Pattern(9, 6, 24.5)


def plain_opencv(folder: Path) -> tuple[np.ndarray, float]:
    """The reference: OpenCV's own sample recipe, written out independently."""
    objects = np.zeros((54, 3), np.float32)
    objects[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2)
    object_points, image_points = [], []
    for path in sorted(folder.glob("*.jpg")):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        found, corners = cv2.findChessboardCorners(gray, (9, 6))
        if found:
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
            image_points.append(cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria))
            object_points.append(objects)
    rms, K, *_ = cv2.calibrateCamera(object_points, image_points, gray.shape[::-1], None, None)
    return K, rms


# ----------------------------------------------------------------- photos


@needs_chessboards
def test_photo_calibration_agrees_with_plain_opencv(tmp_path, capsys):
    out = tmp_path / "cal.json"
    code = main(
        ["calibrate", "--images", str(CHESSBOARDS), "--pattern", "9x6", "--square", "1", "--out", str(out), "--quiet"]
    )
    assert code == 0
    data = json.loads(out.read_text())
    K, reference = np.array(data["K"]), plain_opencv(CHESSBOARDS)[0]
    assert K.shape == (3, 3)  # a public contract (docs/conventions.md)
    assert abs(K[0, 0] / reference[0, 0] - 1) < 0.005 and abs(K[1, 1] / reference[1, 1] - 1) < 0.005
    assert abs(K[0, 2] - reference[0, 2]) < 2 and abs(K[1, 2] - reference[1, 2]) < 2
    # The figures the data's README quotes for plain OpenCV on these 13 views.
    assert K[0, 0] == pytest.approx(536.07, abs=0.5) and K[1, 2] == pytest.approx(235.54, abs=0.5)
    assert data["rms"] == pytest.approx(0.41, abs=0.02)
    assert data["image_size"] == [640, 480] and len(data["dist"]) == 5
    assert data["rig_id"] == "opencv-chessboard-left" and data["date"]
    assert len(data["per_view"]) == 13 and all(v["rms_px"] > 0 for v in data["per_view"])
    assert len(data["degrees_per_pixel"]) == 2
    # Hand-held photos are no rotation-only sweep: the user is told not to trust the thesis figure.
    assert 'keep conversion = "ray"' in capsys.readouterr().out
    loaded = Calibration.load(out)
    np.testing.assert_allclose(loaded.K, K)


def _copy_some(folder: Path, names: list[str]) -> None:
    folder.mkdir()
    for name in names:
        shutil.copy(CHESSBOARDS / name, folder / name)


@needs_chessboards
def test_board_missing_from_most_images_is_bad_input(tmp_path, capsys):
    folder = tmp_path / "photos"
    _copy_some(folder, ["left01.jpg", "left02.jpg"])
    for index in range(6):  # photos of something else, same size
        cv2.imwrite(str(folder / f"wall{index}.png"), np.full((480, 640, 3), 90 + index * 10, np.uint8))
    assert main(["calibrate", "--images", str(folder), "--out", str(tmp_path / "c.json"), "--quiet"]) == 2
    message = capsys.readouterr().err
    assert "found in only 2 of 8 images" in message and "wall0.png" in message
    assert not (tmp_path / "c.json").exists()


@needs_chessboards
def test_counting_squares_instead_of_corners_gets_a_hint(tmp_path, capsys):
    assert (
        main(
            [
                "calibrate",
                "--images",
                str(CHESSBOARDS),
                "--pattern",
                "10x7",
                "--quiet",
                "--out",
                str(tmp_path / "c.json"),
            ]
        )
        == 2
    )
    assert "try --pattern 9x6" in capsys.readouterr().err


@needs_chessboards
def test_mixed_resolutions_are_bad_input(tmp_path, capsys):
    folder = tmp_path / "photos"
    _copy_some(folder, ["left01.jpg", "left02.jpg", "left03.jpg"])
    small = cv2.resize(cv2.imread(str(CHESSBOARDS / "left04.jpg")), (320, 240))
    cv2.imwrite(str(folder / "left04.jpg"), small)
    assert main(["calibrate", "--images", str(folder), "--quiet", "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "left04.jpg" in err and "320×240" in err and "640×480" in err


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--images", "/no/such/folder"], "is not a folder"),
        (["--images", "{empty}"], "holds no images"),
        (["--images", "{empty}", "--pattern", "9by6"], "COLUMNSxROWS"),
        (["--images", "{empty}", "--square", "-2"], "positive side"),
        (["--site", "{site}", "--centre", "left"], "PAN,TILT"),
        (["--site", "{site}", "--poses", "3"], "at least 9 poses"),
        (["--site", "{empty}/site.toml"], "site.toml"),
    ],
)
def test_bad_arguments_exit_2(tmp_path, capsys, argv, expected):
    (tmp_path / "empty").mkdir()
    argv = [
        a.replace("{empty}", str(tmp_path / "empty")).replace("{site}", str(REPO / "configs" / "site.example.toml"))
        for a in argv
    ]
    assert main(["calibrate", *argv, "--quiet"]) == 2
    assert expected in capsys.readouterr().err


# ----------------------------------------------------------------- the JSON and resolution


def test_json_round_trip_and_bad_fields(tmp_path):
    calibration = Calibration.ideal(1920, 1080, 4800.0, rig_id="bench-2")
    path = tmp_path / "c.json"
    calibration.save(path)
    loaded = Calibration.load(path)
    np.testing.assert_allclose(loaded.K, calibration.K)
    assert loaded.image_size == (1920, 1080) and loaded.id == calibration.id
    path.write_text(json.dumps({"K": [[1, 0], [0, 1]], "image_size": [640], "dist": ["a"], "degrees_per_pixel": [0.1]}))
    with pytest.raises(BadInput) as error:
        Calibration.load(path)
    keys = {p.key for p in error.value.problems}
    assert keys == {"K", "image_size", "dist", "degrees_per_pixel"}
    path.write_text('{\n  "K": ,\n}')
    with pytest.raises(BadInput) as error:
        Calibration.load(path)
    assert error.value.problems[0].line == 2


def test_calibration_at_another_resolution_is_refused(tmp_path):
    path = tmp_path / "c.json"
    Calibration.ideal(640, 480, 536.0).save(path)
    calibration = Calibration.load(path)
    with pytest.raises(CalibrationMismatch) as error:
        calibration.check_resolution(1920, 1080)
    message = str(error.value)
    assert str(path) in message and "640×480" in message and "recalibrate" in message
    with pytest.raises(CalibrationMismatch):
        calibration.offset_to_target(0.1, 0.1, width=1920, height=1080, zoom_level=0, pan=0, tilt=0)
    # A binned mode of the same sensor keeps the aspect ratio and scales K.
    np.testing.assert_allclose(calibration.camera_matrix(320, 240)[0, 0], 268.0)


# ----------------------------------------------------------------- the conversions


@pytest.mark.parametrize("tilt", [0.0, -35.0])
@pytest.mark.parametrize("zoom_level", [0, 8])
def test_ray_is_exact_across_the_field(tilt, zoom_level):
    calibration = Calibration.ideal(1920, 1080, 4800.0)
    true_K = calibration.camera_matrix(1920, 1080, zoom_level)
    for _, dx, dy in recentring.FIELD_POINTS:
        exact = recentring.exact_centring_pose(true_K, 1920, 1080, 10.0, tilt, dx, dy)
        pan, tilt_to = calibration.offset_to_target(
            dx, dy, width=1920, height=1080, zoom_level=zoom_level, pan=10.0, tilt=tilt
        )
        assert abs(pan - exact[0]) < 1e-6 and abs(tilt_to - exact[1]) < 1e-6


def test_atan_and_thesis_follow_their_formulas_and_err_where_expected():
    calibration = Calibration.ideal(1920, 1080, 4800.0)
    pan, tilt = calibration.offset_to_target(
        0.5, -0.25, width=1920, height=1080, zoom_level=0, pan=3.0, tilt=-35.0, method="atan"
    )
    assert pan == pytest.approx(3.0 + math.degrees(math.atan(480 / 4800)))
    assert tilt == pytest.approx(-35.0 + math.degrees(math.atan(-135 / 4800)))
    pan, _ = calibration.offset_to_target(
        0.5, 0.0, width=960, height=540, zoom_level=4, pan=0.0, tilt=0.0, method="thesis"
    )
    # 240 px of a half-size frame at zoom 4 are 240·2·0.8 px of the calibrated frame.
    assert pan == pytest.approx(240 * 2 * 0.8 * calibration.degrees_per_pixel[0])
    level = {
        (e.point, e.method): e
        for e in recentring.recentring_errors(calibration, calibration.K, 1920, 1080, 0.0, 0.0, STEPS)
    }
    tilted = {
        (e.point, e.method): e
        for e in recentring.recentring_errors(calibration, calibration.K, 1920, 1080, 0.0, -35.0, STEPS)
    }
    assert level[("right edge", "atan")].worst_steps < 0.01  # exact on the axes when level
    assert level[("top-right corner", "atan")].worst_steps > 1  # not off the axes
    assert tilted[("right edge", "atan")].worst_steps > 10  # panning at a tilt is no straight shift
    assert tilted[("right edge", "ray")].worst_steps < 1e-6


def test_ray_undoes_lens_distortion():
    K = np.array([[536.0, 0, 342.4], [0, 536.0, 235.5], [0, 0, 1]])
    dist = np.array([-0.265, -0.047, 0.0018, -0.0003, 0.252])
    calibration = Calibration(K=K, image_size=(640, 480), dist=dist)
    direction = np.array([0.3, -0.2, 1.0])  # a scene point, camera frame
    ((u, v),) = cv2.projectPoints(direction[None], np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    dx, dy = (u - 320) / 320, -(v - 240) / 240
    pan, tilt = calibration.offset_to_target(dx, dy, width=640, height=480, zoom_level=0, pan=0.0, tilt=0.0)
    # Seen from the new pose, through the same lens, the point sits on the image centre.
    seen = geometry.camera_to_world(pan, tilt).T @ geometry.camera_to_world(0.0, 0.0) @ direction
    ((u, v),) = cv2.projectPoints(seen[None], np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    assert abs(u - 320) < 1e-3 and abs(v - 240) < 1e-3


# ----------------------------------------------------------------- the thesis method


def test_euler_zyx_inverts_its_composition():
    roll, yaw, pitch = 7.0, -12.0, 25.0
    R = _rotation("z", roll) @ _rotation("y", yaw) @ _rotation("x", pitch)
    assert fit.euler_zyx(R) == pytest.approx((roll, yaw, pitch))


def _rotation(axis: str, degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def synthetic_sweep(
    K: np.ndarray,
    size: tuple[int, int],
    centre: tuple[float, float],
    origin: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
    reach: tuple[float, float] = (4.0, 2.5),
) -> list[fit.View]:
    """Exact corner positions of a board seen from a grid of gimbal poses."""
    board = origin + PATTERN.object_points()[:, :1] * axis_u + PATTERN.object_points()[:, 1:2] * axis_v
    views = []
    for index, pose in enumerate(sweep.grid_poses(centre, *reach, 30)):
        uv = geometry.project(K, *pose, np.zeros(3), board / 1000.0)
        assert (uv > 0).all() and (uv < size).all()
        views.append(fit.View(f"pose{index:02d}", uv.astype(np.float32).reshape(-1, 1, 2), pose))
    return views


@pytest.mark.parametrize("tilt", [0.0, -35.0])
def test_thesis_degrees_per_pixel_on_a_rotation_sweep(tilt):
    K = np.array([[2400.0, 0, 480], [0, 2400.0, 270], [0, 0, 1]])
    forward = geometry.camera_to_world(0.0, tilt)[:, 2] * 1500.0  # mm
    # Level: a board on the wall, facing the camera (the thesis's assumption);
    # tilted: a board lying on the bench where the head looks.
    axis_u = np.array([24.5, 0, 0])
    axis_v = np.array([0, 0, -24.5]) if tilt == 0 else np.array([0, -24.5, 0])
    origin = forward - 4 * axis_u - 2.5 * axis_v
    views = synthetic_sweep(K, (960, 540), (0.0, tilt), origin, axis_u / 24.5, axis_v / 24.5)
    calibration = fit.build_calibration(views, PATTERN, (960, 540), rig_id="t", source="synthetic")
    assert calibration.K[0, 0] == pytest.approx(2400, rel=1e-3)
    per_pixel = math.degrees(1 / 2400)
    # The board's rotation per pixel is 1/f whatever the tilt ...
    assert calibration.degrees_per_pixel[0] == pytest.approx(per_pixel, rel=0.01)
    assert calibration.degrees_per_pixel[1] == pytest.approx(per_pixel, rel=0.01)
    # ... but the gimbal must pan 1/cos(tilt) as far per pixel, which the thesis method misses.
    gimbal = calibration.extra["degrees_per_pixel_gimbal"]
    assert gimbal[0] == pytest.approx(per_pixel / math.cos(math.radians(tilt)), rel=0.01)
    assert calibration.extra["per_view"][0]["rotation_deg"] == [0.0, 0.0]


def test_a_board_that_hardly_moves_leaves_the_thesis_figure_out():
    K = np.array([[2400.0, 0, 480], [0, 2400.0, 270], [0, 0, 1]])
    forward = geometry.camera_to_world(0.0, -35.0)[:, 2] * 1500.0
    axis_u, axis_v = np.array([1.0, 0, 0]), np.array([0, -1.0, 0])
    views = synthetic_sweep(
        K, (960, 540), (0.0, -35.0), forward - 98 * axis_u - 61 * axis_v, axis_u, axis_v, reach=(0.3, 0.2)
    )
    calibration = fit.build_calibration(views, PATTERN, (960, 540), rig_id="t", source="synthetic")
    assert calibration.degrees_per_pixel is None and calibration.K[0, 0] == pytest.approx(2400, rel=1e-3)
    with pytest.raises(BadInput, match="ray"):
        calibration.offset_to_target(0.1, 0.0, width=960, height=540, zoom_level=0, pan=0, tilt=-35, method="thesis")


def test_grid_poses_start_at_the_centre_and_snake():
    poses = sweep.grid_poses((1.0, -30.0), 5.0, 2.0, 54)
    assert poses[0] == (1.0, -30.0) and len(poses) >= 55
    pans = [p for p, _ in poses[1:]]
    assert min(pans) == pytest.approx(-4.0) and max(pans) == pytest.approx(6.0)
    first_row_end, second_row_start = poses[1:][len(set(pans)) - 1], poses[1:][len(set(pans))]
    assert first_row_end[0] == second_row_start[0]  # the next row starts where the last ended


# ----------------------------------------------------------------- on the simulated rig


def small_site(tmp_path: Path) -> Path:
    """The example site at half resolution and without clutter (same optics: f scales with width)."""
    text = (REPO / "configs" / "site.example.toml").read_text()
    text = (
        text.replace("width = 1920", "width = 960")
        .replace("height = 1080", "height = 540")
        .replace("focal_px = 4800.0", "focal_px = 2400.0")
        .replace("cluttered = true", "cluttered = false")
        .replace('roster = "roster.example.toml"', f'roster = "{REPO / "configs" / "roster.example.toml"}"')
        .replace('output = "../captures"', f'output = "{tmp_path / "captures"}"')
    )
    site = tmp_path / "site.toml"
    site.write_text(text)
    return site


@pytest.mark.slow
def test_on_rig_calibration_recovers_focal_and_recentres(tmp_path):
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--site", str(small_site(tmp_path)), "--out", str(out), "--quiet"]) == 0
    data = json.loads(out.read_text())
    assert len(data["per_view"]) >= 50 and data["rig_id"] == "sim-bench-1"
    fx, fy = data["K"][0][0], data["K"][1][1]
    assert abs(fx / 2400 - 1) < 0.01 and abs(fy / 2400 - 1) < 0.01
    for table in data["recentring_truth"].values():
        ray = [e for e in table if e["method"] == "ray"]
        assert len(ray) == len(recentring.FIELD_POINTS)
        assert all(abs(e["pan_steps"]) <= 1 and abs(e["tilt_steps"]) <= 1 for e in ray)
    measured = [e for e in data["recentring_measured"] if e["method"] == "ray"]
    assert all(abs(e["pan_steps"]) <= 1 and abs(e["tilt_steps"]) <= 1 for e in measured)
    thesis_edge = next(e for e in data["recentring_measured"] if e["method"] == "thesis" and e["where"] == "right edge")
    assert abs(thesis_edge["pan_steps"]) > 5  # the thesis's one figure cannot serve a tilted head
    Calibration.load(out).check_resolution(960, 540)


def test_no_board_in_view_is_bad_input():
    from rig.clock import SimClock
    from rig.rig import Rig
    from rig.sim.devices import SimCamera, SimGimbal, SimZoom
    from rig.sim.world import Lighting, World, WorldConfig

    world = World(
        WorldConfig(
            clutter=0, cluttered=False, bench_x_m=(-1, 1), bench_y_m=(0.4, 2.0), focal_px=600.0, reference_width=320
        ),
        seed=3,
        things=[],
        lighting=Lighting(),
    )
    clock = SimClock()
    gimbal, zoom = SimGimbal(clock), SimZoom()
    rig = Rig(SimCamera(world, gimbal, zoom, clock, 320, 180), gimbal, zoom, clock)
    with pytest.raises(BadInput) as error:
        sweep.calibrate_on_rig(rig, PATTERN, centre=(0.0, -30.0))
    assert "point the camera at the board" in str(error.value)


@needs_chessboards
def test_unreadable_image_is_named(tmp_path, capsys):
    folder = tmp_path / "photos"
    _copy_some(folder, ["left01.jpg", "left02.jpg", "left03.jpg", "left04.jpg"])
    (folder / "left05.jpg").write_bytes(b"not a jpeg")
    assert main(["calibrate", "--images", str(folder), "--quiet", "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "left05.jpg" in err and "cannot read" in err
