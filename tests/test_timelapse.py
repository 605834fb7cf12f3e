"""`selfcam report --plant ID`: one plant's registered time-lapse, on five
nights of the simulated bench imaged by the night code. The simulator knows
where the plant's pot stands on the bench, so the tests can check that the
alignment holds that point still, which the plant mask alone does not."""

from __future__ import annotations

import datetime as dt
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from rig.calibration import geometry
from rig.sim.world import View
from rig.zoom import DigitalZoom
from scheduler import timelapse
from scheduler.captures import CaptureStore, row_from_sidecar
from scheduler.cli import main
from scheduler.growth import Capture, plant_mask
from scheduler.rigs import sim_world
from scheduler.roster import load_roster
from scheduler.runner import NightRequest, run_night
from scheduler.site import load_site
from tests.conftest import ROSTER_TEMPLATE, SITE_TEMPLATE
from tests.night_sites import small_frames

NIGHTS = 5
FIRST_NIGHT = dt.date(2026, 12, 1)


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    """Five nights of plant A1 alone on the 320×180 bench (the rig zooms out
    from level 16 to 12 as it grows); returns the site config."""
    folder = tmp_path_factory.mktemp("timelapse")
    (folder / "site.toml").write_text(small_frames(SITE_TEMPLATE))
    (folder / "roster.toml").write_text("[[plant]]" + ROSTER_TEMPLATE.split("[[plant]]")[1])
    site = load_site(folder / "site.toml")
    roster = load_roster(site.roster_path, site.limits)
    for day in range(NIGHTS):
        assert run_night(NightRequest(site, roster, FIRST_NIGHT + dt.timedelta(days=day), day)).complete
    return site.path


@pytest.fixture
def captures_copy(bench: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(bench.parent / "captures", tmp_path / "captures"))


def pot_in_image(site_path: Path, capture: Capture, image_shape: tuple[int, ...]) -> np.ndarray:
    """Where the simulator put the plant's pot on the bench, in the image's
    pixels (homogeneous): the same point of the world every night."""
    site = load_site(site_path)
    world = sim_world(site, load_roster(site.roster_path, site.limits))
    pose = json.loads(capture.image.with_suffix(".json").read_text())
    plant = world.subject(capture.plant_id)
    view = View(pose["pan"], pose["tilt"], pose["zoom"], image_shape[1], image_shape[0])
    uv = geometry.project(world.camera_matrix(view), view.pan, view.tilt, world.centre, [[plant.x, plant.y, 0.0]])
    return np.array([uv[0, 0], uv[0, 1], 1.0])


def spread(points: np.ndarray) -> float:
    """The farthest any point lies from their mean, pixels."""
    return float(np.linalg.norm(points - points.mean(axis=0), axis=1).max())


def test_selfcam_report_plant_writes_a_gif_an_mp4_and_a_dated_strip(bench, capsys):
    assert main(["report", "--plant", "A1", "--site", str(bench)]) == 0
    reports = bench.parent / "captures" / "reports"
    printed = capsys.readouterr().out
    for name in ("A1-timelapse.gif", "A1-timelapse.mp4", "A1-timelapse-strip.png"):
        assert str(reports / name) in printed
    with Image.open(reports / "A1-timelapse.gif") as gif:
        assert gif.n_frames == NIGHTS and gif.size == (timelapse.FRAME_SIZE,) * 2
    video = cv2.VideoCapture(str(reports / "A1-timelapse.mp4"))
    assert video.get(cv2.CAP_PROP_FRAME_COUNT) == NIGHTS
    assert video.get(cv2.CAP_PROP_FRAME_WIDTH) == timelapse.FRAME_SIZE
    video.release()
    strip = cv2.imread(str(reports / "A1-timelapse-strip.png"))
    assert strip.shape == (timelapse.THUMB_SIZE + timelapse.LABEL_HEIGHT, NIGHTS * timelapse.THUMB_SIZE, 3)
    label_band = strip[timelapse.THUMB_SIZE :]
    for night in range(NIGHTS):  # dark text under every thumbnail
        x = night * timelapse.THUMB_SIZE
        assert (label_band[:, x : x + timelapse.THUMB_SIZE] < 100).any()
    assert not list(reports.glob(".*")), "no temporary file left behind"


def test_the_registration_holds_the_pot_still_where_the_pose_alone_does_not(bench):
    series = timelapse.plant_series(bench.parent / "captures", "A1")
    assert len({c.zoom for c in series}) > 2, "the nights must differ in zoom for the scale to be tested"
    frames = timelapse.aligned_frames(series)
    assert [f.alignment for f in frames] == ["reference"] + ["registered"] * (NIGHTS - 1)
    images = [cv2.imread(str(c.image)) for c in series]
    pots = [pot_in_image(bench, c, image.shape) for c, image in zip(series, images, strict=True)]
    registered = np.array([frame.warp @ pot for frame, pot in zip(frames, pots, strict=True)])
    scale = timelapse.frame_scale(series, [image.shape[:2] for image in images], timelapse.FRAME_SIZE)
    pose_only = np.array(
        [
            timelapse.pose_warp(c, image, scale, timelapse.FRAME_SIZE) @ pot
            for c, image, pot in zip(series, images, pots, strict=True)
        ]
    )
    assert spread(registered) < 1.5, registered
    assert spread(pose_only) > 3 * spread(registered), "the test needs nights the pose alone leaves apart"
    centre = (timelapse.FRAME_SIZE - 1) / 2
    for frame in frames:
        moments = cv2.moments(plant_mask(frame.image), binaryImage=True)
        centroid = np.array([moments["m10"], moments["m01"]]) / moments["m00"]
        assert np.linalg.norm(centroid - centre) < 8, (frame.capture.night, centroid)


def test_the_frames_share_one_scale_in_level_0_pixels(bench):
    """A world distance (the pot's centre to a point 5 cm off it) spans the
    same frame pixels every night, whatever the zoom."""
    series = timelapse.plant_series(bench.parent / "captures", "A1")
    frames = timelapse.aligned_frames(series)
    site = load_site(bench)
    world = sim_world(site, load_roster(site.roster_path, site.limits))
    plant = world.subject("A1")
    lengths = []
    for frame in frames:
        pose = json.loads(frame.capture.image.with_suffix(".json").read_text())
        view = View(pose["pan"], pose["tilt"], pose["zoom"], 320, 180)
        ends = [[plant.x, plant.y, 0.0], [plant.x + 0.05, plant.y, 0.0]]
        uv = geometry.project(world.camera_matrix(view), view.pan, view.tilt, world.centre, ends)
        a, b = (frame.warp @ [u, v, 1.0] for u, v in uv)
        lengths.append(np.linalg.norm(a - b))
    assert max(lengths) / min(lengths) < 1.01, lengths


def test_a_crop_saved_at_the_cameras_own_pixels_and_its_upsampled_copy_get_the_same_scale(tmp_path):
    """Three nights of one still scene, a disc on a speckled bench: level 0,
    level 8 saved as the sensor's own pixels of the window (a smaller image),
    level 8 scaled back to the sensor's size. The disc is one size in every frame."""
    rng = np.random.default_rng(3)
    scene = rng.integers(60, 120, (180, 320, 3), dtype=np.uint8)
    cv2.circle(scene, (160, 90), 20, (40, 170, 60), -1)
    zoom = DigitalZoom(8)
    store = CaptureStore(tmp_path)
    for day, (level, image) in enumerate([(0, scene), (8, zoom.crop(scene)), (8, zoom.apply(scene))]):
        taken = dt.datetime(2026, 12, 1 + day, 22, tzinfo=dt.UTC)
        sidecar = {
            "plant_id": "C1",
            "night": taken.date().isoformat(),
            "time": taken.isoformat(),
            "status": "converged",
            "zoom": level,
            "sensor_size": [320, 180],
        }
        paths = store.paths(taken.date(), "C1", taken)
        store.save(paths, image, sidecar)
        store.append(row_from_sidecar(sidecar, store.relative(paths.image), store.relative(paths.sidecar)))
    series = timelapse.plant_series(tmp_path, "C1")
    assert [c.sensor_width for c in series] == [320] * 3
    frames = timelapse.aligned_frames(series)
    areas = [np.count_nonzero(plant_mask(frame.image)) for frame in frames]
    assert max(areas) / min(areas) < 1.05, areas


def test_registration_recovers_a_known_shift_and_turn(bench):
    frame = timelapse.aligned_frames(timelapse.plant_series(bench.parent / "captures", "A1"))[2]
    centre = (timelapse.FRAME_SIZE - 1) / 2
    moved = cv2.getRotationMatrix2D((centre, centre), 1.5, 1.0)
    moved[:, 2] += (6.5, -4.25)
    size = (timelapse.FRAME_SIZE,) * 2
    moving = cv2.warpAffine(frame.image, moved, size)
    shown = cv2.warpAffine(frame.shown, moved, size, flags=cv2.INTER_NEAREST)
    found = timelapse.register(frame.image, moving, cv2.bitwise_and(frame.shown, shown))
    assert np.abs(found[:, :2] - moved[:, :2]).max() < 2e-3  # the turn
    assert np.abs(found[:, 2] - moved[:, 2]).max() < 0.2  # the shift, pixels


def test_a_night_that_does_not_register_keeps_its_pose_alignment_and_the_chain_goes_on(captures_copy, caplog):
    # The fourth night is the stranger: the fifth then registers to the third, two nights of growth
    # and two zoom levels (14 and 12) apart, past the stranger it cannot register to.
    series = timelapse.plant_series(captures_copy, "A1")
    stranger = np.random.default_rng(1).integers(0, 256, (180, 320, 3), dtype=np.uint8)
    cv2.circle(stranger, (160, 90), 25, (40, 170, 60), -1)  # a "plant" on a scene like no other night's
    cv2.imwrite(str(series[3].image), stranger)
    with caplog.at_level(logging.WARNING, logger="scheduler.timelapse"):
        frames = timelapse.aligned_frames(series)
    assert [f.alignment for f in frames] == ["reference", "registered", "registered", "pose", "registered"]
    assert f"{series[3].image}: ECC" in caplog.text and "keeps its pose-only alignment" in caplog.text
    centre = (timelapse.FRAME_SIZE - 1) / 2
    moments = cv2.moments(plant_mask(frames[3].image), binaryImage=True)
    assert np.allclose(np.array([moments["m10"], moments["m01"]]) / moments["m00"], centre, atol=1.0)


def test_without_an_mp4_encoder_the_gif_and_strip_are_still_written(captures_copy, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(timelapse, "MP4_CODEC", "zzzz")  # no encoder has this tag
    with caplog.at_level(logging.WARNING, logger="scheduler.timelapse"):
        paths = timelapse.write_timelapse(captures_copy, "A1", tmp_path / "out")
    assert sorted(paths) == ["gif", "strip"] and all(p.is_file() for p in paths.values())
    assert not (tmp_path / "out" / "A1-timelapse.mp4").exists()
    assert "no MP4 written" in caplog.text


def test_bad_input_is_named_and_exits_2(captures_copy, tmp_path, capsys):
    assert main(["report", "--plant", "Z9", "--captures", str(captures_copy)]) == 2
    assert "--plant = 'Z9': no images of this plant; plants with images: A1" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", "--plant", "A1", "--captures", str(tmp_path / "empty")]) == 2
    assert "manifest.csv: --captures: no manifest" in capsys.readouterr().err
    gone = timelapse.plant_series(captures_copy, "A1")[1].image
    gone.unlink()
    assert main(["report", "--plant", "A1", "--captures", str(captures_copy)]) == 2
    assert f"[A1] image = '{gone.relative_to(captures_copy)}': the image is missing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["report", "--captures", str(captures_copy)])  # neither --night nor --plant
    assert exit_.value.code == 2
