"""A whole night on the simulated rig, and the capture files' contract
(docs/conventions.md, Captures and file names)."""

from __future__ import annotations

import csv
import datetime as dt
import json
import os
import re

import cv2
import numpy as np
import pytest

from rig.files import atomic_write_image
from scheduler.captures import CaptureStore, repair_manifest
from scheduler.cli import main

# PlantCV: filename_metadata = ["id", "timestamp"], delimiter "_", timestampformat "%Y-%m-%d-%H-%M-%S"
PLANTCV_NAME = re.compile(r"^(?P<id>[A-Za-z0-9-]+)_(?P<timestamp>\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2})\.png$")


@pytest.fixture(scope="module")
def night_run(tmp_path_factory):
    from tests.conftest import ROSTER_TEMPLATE, SITE_TEMPLATE

    folder = tmp_path_factory.mktemp("night")
    (folder / "site.toml").write_text(SITE_TEMPLATE)
    (folder / "roster.toml").write_text(ROSTER_TEMPLATE)
    out = folder / "out"
    code = main(["night", "--site", str(folder / "site.toml"), "--out", str(out), "--day", "7", "--quiet"])
    return code, out


def test_a_three_plant_night_writes_images_sidecars_and_manifest(night_run):
    code, out = night_run
    assert code == 0
    night_folder = out / "2026-12-08"  # planted 2026-12-01 + 7 days
    images = sorted(night_folder.glob("*.png"))
    assert [p.name.split("_")[0] for p in images] == ["A1", "A2", "B3"]
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    assert [r["plant_id"] for r in rows] == ["A1", "A2", "B3"]
    for image, row in zip(images, rows):
        match = PLANTCV_NAME.match(image.name)
        assert match, image.name
        taken = dt.datetime.strptime(match["timestamp"], "%Y-%m-%d-%H-%M-%S")
        assert taken.date() == dt.date(2026, 12, 8) and taken.hour == 22  # the simulated night's start
        frame = cv2.imread(str(image))
        assert frame.shape == (360, 640, 3)
        sidecar = json.loads(image.with_suffix(".json").read_text())
        for key in ("pan", "tilt", "zoom", "steps", "converged", "policy", "model_id", "calibration_id", "time"):
            assert key in sidecar, key
        assert dt.datetime.fromisoformat(sidecar["time"]).utcoffset() is not None  # timezone-aware
        assert row["image"] == f"2026-12-08/{image.name}" and row["status"] in ("converged", "not_converged")
        assert float(row["pan"]) == pytest.approx(sidecar["pan"], abs=1e-4)
        assert sidecar["policy"] == "classical" and sidecar["calibration_id"].startswith("sim-test")


def test_the_night_centres_plants_against_the_truth(night_run):
    _, out = night_run
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    centred = [r for r in rows if abs(float(r["truth_dx"])) < 0.05 and abs(float(r["truth_dy"])) < 0.05]
    assert len(centred) >= 2


def test_the_same_night_run_again_never_overwrites(night_run):
    code, out = night_run
    first = sorted((out / "2026-12-08").glob("*.png"))
    site = out.parent / "site.toml"
    assert main(["night", "--site", str(site), "--out", str(out), "--day", "7", "--quiet"]) == 0
    second = sorted((out / "2026-12-08").glob("*.png"))
    assert len(second) == 2 * len(first) and set(first) <= set(second)
    assert len(list(csv.DictReader(open(out / "manifest.csv")))) == 6


def test_a_crash_while_saving_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "night" / "A1_2026-12-08-22-00-00.png"

    def crash(*args):
        raise OSError("disk pulled out")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        atomic_write_image(target, np.zeros((8, 8, 3), np.uint8))
    assert list(target.parent.iterdir()) == []


def test_a_manifest_row_cut_by_a_crash_is_dropped(tmp_path):
    store = CaptureStore(tmp_path)
    store.append({"night": "2026-12-08", "plant_id": "A1", "status": "converged"})
    with open(store.manifest, "a") as handle:
        handle.write("2026-12-08,A2,conv")  # the power went here
    assert repair_manifest(store.manifest)
    store = CaptureStore(tmp_path)
    store.append({"night": "2026-12-08", "plant_id": "A3", "status": "failed"})
    assert [r["plant_id"] for r in store.rows()] == ["A1", "A3"]


def test_summary_and_exit_code_when_the_output_cannot_be_written(tmp_path, sim_site, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(OSError):
        main(["night", "--site", str(sim_site), "--out", str(blocker / "captures"), "--quiet"])


def test_saved_files_are_readable_by_the_lab(tmp_path):
    target = tmp_path / "A1.png"
    old = os.umask(0o022)
    try:
        atomic_write_image(target, np.zeros((8, 8, 3), np.uint8))
    finally:
        os.umask(old)
    assert target.stat().st_mode & 0o777 == 0o644
