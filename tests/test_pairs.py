"""Keeping the night's move frames as labelled pairs (scheduler/pairs.py,
docs/flywheel.md): real simulated nights with the classical policy, at 320×180."""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.soak import MisbehavingPolicy
from rig.rig import Pose
from scheduler.night import PlantResult
from scheduler.pairs import (
    LABELS_CSV,
    OFF_THE_PLANT,
    PROVENANCE_CSV,
    STEPS_JSON,
    PairKeeper,
    frame_name,
    label_site_night,
    night_folder,
    night_label_files,
    read_summary,
)
from scheduler.roster import Plant, load_roster
from scheduler.runner import NightHooks, NightRequest, run_night
from scheduler.site import load_site
from selfcam_data.labels import read_labels
from selfcam_jax.action import Action, DeadBands
from selfcam_jax.classical import ClassicalPolicy
from tests.conftest import ROSTER_TEMPLATE, SITE_TEMPLATE
from tests.night_sites import SIX_PLANTS, SOWN, small_frames

DAY = 7
NIGHT = SOWN + dt.timedelta(days=DAY)
PAIRS_WIDTH = 256  # below the 320-pixel frames, so that keeping downsizes
# A world in which most of the six pots take moves to converge, with
# ../shared's real plant texture or without it (in seed 7's, two pots gave
# every pair, and one of them is drawn from that texture).
WORLD_SEED = 3


def _site(folder: Path, roster: str, keep: bool):
    folder.mkdir(parents=True, exist_ok=True)
    flywheel = f"\n[flywheel]\nkeep_pairs = {'true' if keep else 'false'}\npairs_width = {PAIRS_WIDTH}\n"
    site_text = small_frames(SITE_TEMPLATE).replace("seed = 7", f"seed = {WORLD_SEED}")
    assert f"seed = {WORLD_SEED}" in site_text, "the test site's [sim] seed line has changed"
    (folder / "site.toml").write_text(site_text + flywheel)
    (folder / "roster.toml").write_text(roster)
    site = load_site(folder / "site.toml")
    return site, load_roster(site.roster_path, site.limits)


def _night(folder: Path, keep: bool, roster: str = SIX_PLANTS):
    site, plants = _site(folder, roster, keep)
    return site, run_night(NightRequest(site, plants, NIGHT, DAY))


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    """The six-pot bench imaged on one night with pairs kept, and the same night without."""
    root = tmp_path_factory.mktemp("pairs")
    kept_site, kept = _night(root / "kept", keep=True)
    plain_site, plain = _night(root / "plain", keep=False)
    return kept_site.output, kept, plain_site.output, plain


def test_keeping_changes_nothing_the_night_saves(nights):
    kept_out, kept, plain_out, plain = nights
    assert kept.complete and plain.complete
    assert (kept_out / "manifest.csv").read_bytes() == (plain_out / "manifest.csv").read_bytes()
    images = sorted(p.relative_to(kept_out) for p in (kept_out / NIGHT.isoformat()).glob("*.png"))
    assert images == sorted(p.relative_to(plain_out) for p in (plain_out / NIGHT.isoformat()).glob("*.png"))
    for image in images:
        assert (kept_out / image).read_bytes() == (plain_out / image).read_bytes(), image
        sidecars = [json.loads((out / image).with_suffix(".json").read_text()) for out in (kept_out, plain_out)]
        for sidecar in sidecars:
            sidecar.pop("run")  # each run's own id
        assert sidecars[0] == sidecars[1]
    assert not (plain_out / "pairs").exists()


def test_every_frame_of_a_converged_plant_is_kept_downsized(nights):
    kept_out, kept, _, _ = nights
    folder = night_folder(kept_out, NIGHT)
    converged = [r for r in kept.results if r.converged]
    assert converged
    for result in converged:
        record = json.loads((folder / result.plant.id / STEPS_JSON).read_text())
        steps = [frame["step"] for frame in record["frames"]]
        assert steps == list(range(len(result.trace)))  # one kept frame per frame the policy saw
        assert [(f["pan"], f["tilt"], f["zoom"]) for f in record["frames"]] == [
            (t["pan"], t["tilt"], t["zoom"]) for t in result.trace
        ]
        assert record["converged_step"] == steps[-1]
        assert record["converged"] == {"pan": result.pose.pan, "tilt": result.pose.tilt, "zoom": result.pose.zoom}
        assert record["run"] == kept.run.id and record["frames"][0]["policy"] == "classical"
        for step in steps:
            image = folder / result.plant.id / frame_name(step)
            assert image.read_bytes()[:2] == b"\xff\xd8"  # JPEG
            assert cv2.imread(str(image)).shape == (144, PAIRS_WIDTH, 3)  # 320×180 at 256 wide


def test_a_fallback_runs_frames_follow_the_models_under_one_count(tmp_path):
    site, plants = _site(tmp_path, ROSTER_TEMPLATE, keep=True)
    stalling = NightHooks(wrap_policy=lambda p: MisbehavingPolicy(p, "stall"))  # never converges
    outcome = run_night(NightRequest(site, plants, NIGHT, DAY, max_steps=2), hooks=stalling)
    result = next(r for r in outcome.results if r.converged and r.fallback == "classical")
    record = json.loads((night_folder(site.output, NIGHT) / result.plant.id / STEPS_JSON).read_text())
    policies = [frame["policy"] for frame in record["frames"]]
    assert policies == ["faulty-model"] * 3 + ["classical"] * (len(policies) - 3)  # three frames: two moves
    assert [frame["step"] for frame in record["frames"]] == list(range(len(policies)))
    assert record["converged_step"] == len(policies) - 1


def test_a_plant_that_did_not_converge_keeps_no_pairs(tmp_path):
    site, plants = _site(tmp_path, SIX_PLANTS, keep=True)
    outcome = run_night(NightRequest(site, plants, NIGHT, DAY, max_steps=1))  # one move: too few for some
    unconverged = [r.plant.id for r in outcome.results if not r.converged]
    assert unconverged, "the test needs a plant that does not converge in one move"
    folder = night_folder(site.output, NIGHT)
    for plant_id in unconverged:
        assert not (folder / plant_id).exists()
    assert {p.name for p in folder.iterdir() if p.is_dir()} == {r.plant.id for r in outcome.results if r.converged}


def test_the_labels_read_back_with_their_partners_zoom_and_provenance(nights):
    kept_out, kept, _, _ = nights
    folder = night_folder(kept_out, NIGHT)
    assert night_label_files(kept_out) == [folder / LABELS_CSV]
    rows = read_labels(folder / LABELS_CSV)
    provenance = list(csv.DictReader(open(folder / PROVENANCE_CSV)))
    assert [p["image"] for p in provenance] == [r.image for r in rows]
    summary = read_summary(kept_out, NIGHT)
    assert summary["pairs"] >= 5 and summary["rows"] == len(rows)  # most of the six pots take moves
    for row, origin in zip(rows, provenance):
        assert (folder / row.image).is_file()
        assert row.object_id == origin["plant_id"] and row.scene_id == NIGHT.isoformat()
        assert row.source == "rig" and row.subset == "train" and row.is_plant
        assert (row.width, row.height) == (PAIRS_WIDTH, 144)
        assert row.true_dx is not None and row.true_dy is not None
        assert row.zoom == int(origin["converged_zoom"]) - int(origin["zoom"]) >= 0
        assert origin["run"] == kept.run.id and origin["policy"] == "classical"
        if row.centred_image:
            assert (folder / row.centred_image).is_file() and row.inliers >= 12
        else:  # the converged frame: its own centre
            assert (row.x_px, row.y_px, row.zoom, row.true_dx, row.true_dy) == (0, 0, 0, 0, 0)
            record = json.loads((folder / origin["plant_id"] / STEPS_JSON).read_text())
            assert origin["step"] == str(record["converged_step"])


def test_the_sift_labels_agree_with_the_simulators_truth(nights):
    """The truth is computed from the two poses through the ideal pinhole;
    the labels are measured by SIFT on what the simulator rendered, so their
    agreement checks both. Measured on this night: median 0.22 px, max 0.45 px
    over 10 pairs at 256×144 (0.25 and 0.49 px without ../shared's plant
    texture, which changes the world's plants)."""
    kept_out, _, _, _ = nights
    error = read_summary(kept_out, NIGHT)["label_error_px"]
    assert error["count"] >= 5, error
    assert error["median"] <= 0.5 and error["max"] <= 1.5, error
    rows = [r for r in read_labels(night_folder(kept_out, NIGHT) / LABELS_CSV) if r.centred_image]
    pixels = [np.hypot((r.dx - r.true_dx) * r.width / 2, (r.dy - r.true_dy) * r.height / 2) for r in rows]
    assert np.median(pixels) == pytest.approx(error["median"], abs=1e-3)


def test_labelling_a_past_night_again_gives_the_same_labels(nights, tmp_path):
    kept_out, _, _, _ = nights
    folder = night_folder(kept_out, NIGHT)
    before = (folder / LABELS_CSV).read_text()
    site = load_site(kept_out.parent / "site.toml")
    summary = label_site_night(site, kept_out, NIGHT)
    assert (folder / LABELS_CSV).read_text() == before and summary == read_summary(kept_out, NIGHT)


def _keeper_night(root: Path, night: dt.date, max_bytes: int, frames: int = 3) -> PairKeeper:
    """A keeper given one converged plant's noisy frames (about 100 kB each as JPEG)."""
    keeper = PairKeeper(root, night, 320, max_bytes)
    plant, pose = Plant("P0", "pot", 0.0, -30.0, 4), Pose(0.0, -30.0, 4)
    rng = np.random.default_rng(0)
    for _ in range(frames):
        keeper.keep_frame(plant, pose, rng.integers(0, 255, (180, 320, 3), dtype=np.uint8), ClassicalPolicy())
    keeper.plant_done(PlantResult(plant, status="converged", pose=pose))
    keeper.close()
    return keeper


def test_the_disk_bound_drops_the_oldest_night_first(tmp_path):
    for day in (1, 3):
        _keeper_night(tmp_path, SOWN + dt.timedelta(days=day), 10**9)
    pairs = tmp_path / "pairs"
    night_bytes = sum(p.stat().st_size for p in (pairs / "2026-12-02").rglob("*"))
    keeper = _keeper_night(tmp_path, NIGHT, max_bytes=int(2.5 * night_bytes))
    assert not keeper.stopped
    assert sorted(p.name for p in pairs.iterdir()) == ["2026-12-04", NIGHT.isoformat()]


def test_a_night_over_the_bound_alone_stops_keeping_and_keeps_no_half_plant(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="selfcam.pairs"):
        keeper = _keeper_night(tmp_path, NIGHT, max_bytes=150_000)
    assert "pairs_max_mb" in keeper.stopped and "stopped keeping" in caplog.text
    assert not (night_folder(tmp_path, NIGHT) / "P0").exists()


def test_a_keeping_failure_does_not_fail_the_night(tmp_path, caplog):
    site, plants = _site(tmp_path, ROSTER_TEMPLATE, keep=True)
    site.output.mkdir(parents=True)
    (site.output / "pairs").write_text("a file where the pairs folder should be")
    with caplog.at_level(logging.WARNING, logger="selfcam.pairs"):
        outcome = run_night(NightRequest(site, plants, NIGHT, DAY))
    assert outcome.complete and len(list((site.output / NIGHT.isoformat()).glob("*.png"))) == 3
    assert "stopped keeping for night" in caplog.text


class WanderThenStop:
    """A model that sends the head away from the plant, then says it is centred."""

    name, model_id = "wandering-model", "wandering-model-1"

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, frame_bgr, zoom_level=None) -> Action:
        self.calls += 1
        # every plant: one move up, off the row of pots to the bench behind, then "converged"
        dy = 0.0 if self.calls % 2 == 0 else 0.6
        return Action.from_offsets(0.0, dy, 0, DeadBands(zoom=1))


def test_a_model_that_converged_off_the_plant_gives_no_pairs(tmp_path):
    site, plants = _site(tmp_path, SIX_PLANTS, keep=True)
    wandering = NightHooks(wrap_policy=lambda p: WanderThenStop())
    outcome = run_night(NightRequest(site, plants, NIGHT, DAY), hooks=wandering)
    assert all(r.converged and r.fallback == "" for r in outcome.results), [r.error for r in outcome.results]
    summary = read_summary(site.output, NIGHT)
    assert summary["pairs"] == 0 and summary["rejected"] == {OFF_THE_PLANT: 2 * len(outcome.results)}
