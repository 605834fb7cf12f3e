"""bench.saliency: its scores on known maps, and a real run on the procedural
bench with a tiny trained saliency model."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
from tiny_dataset import make_dataset, tiny_config

from bench.saliency import MapScores, at_size, iou
from selfcam_jax.checkpoint import MODEL_FORMAT, write_model
from selfcam_jax.nets import build_frame_to_action, init_variables
from selfcam_jax.train import RunOptions, train

REPO = Path(__file__).resolve().parents[1]


def tiny_run(folder: Path) -> Path:
    """A run folder with a saliency net, one epoch of each stage."""
    labels = make_dataset(folder / "data", objects=4, views=3, test_objects=1)
    train(tiny_config(folder, labels, saliency=True, epochs=1), folder / "run", RunOptions(quiet=True))
    return folder / "run"


def test_scores_of_known_maps():
    subject = np.zeros((4, 4), np.float32)
    subject[:2, :2] = 1  # 4 pixels
    plants = subject.copy()
    plants[3, 3] = 1  # a neighbour's pixel
    soft = np.zeros((4, 4), np.float32)
    soft[:2, :1] = 0.9  # 2 of the subject's pixels, softly
    scores = MapScores()
    scores.add(True, soft, subject, plants)
    scores.add(False, np.zeros_like(soft), subject, plants)
    assert scores.iou_subject == [0.5, 0.0]
    assert scores.iou_plants == [pytest.approx(2 / 5), 0.0]
    assert scores.mae == [pytest.approx((2 * 0.1 + 2) / 16), pytest.approx(4 / 16)]
    assert scores.row("x").startswith("| x | 2 | 50% | 0.194 | 0.25 | 0.20 |")
    assert iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def test_masks_are_squashed_as_the_frame_is():
    mask = np.zeros((90, 160), np.uint8)
    mask[:, :80] = 255  # the left half of a wide frame stays the left half of the square
    square = at_size(mask, 32)
    assert square.shape == (32, 32) and square[:, :16].all() and not square[:, 16:].any()


@pytest.mark.slow
def test_the_bench_runs_on_the_procedural_bench_and_writes_its_sheet(tmp_path):
    run = tiny_run(tmp_path)
    sheet = tmp_path / "sheet.png"
    command = [sys.executable, "-m", "bench.saliency", "--model", str(run), "--world", "procedural"]
    command += ["--seeds", "101", "--views", "1", "--size", "640x360", "--sheet", str(sheet)]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    rows = {line.split(" / ")[0].strip("| "): line for line in result.stdout.splitlines() if " / procedural" in line}
    assert set(rows) == {"vegetation index", "classical subject"} | {k for k in rows if k.startswith("saliency ")}
    classical_iou = float(rows["classical subject"].split("|")[5])
    assert classical_iou > 0.3  # the classical policy finds drawn plants; a misaligned truth would not score
    image = cv2.imread(str(sheet))
    assert image is not None and image.shape[0] == 3 * 32  # frame, saliency map, classical subject


def vegetation_model(folder: Path) -> Path:
    """A model folder whose fourth channel is the vegetation map (untrained: only its kind matters here)."""
    net = build_frame_to_action("resnet18", in_channels=4, width=1 / 16)
    description = {
        "format": MODEL_FORMAT,
        "model_id": "vegetation-untrained",
        "arch": "resnet18",
        "width": 1 / 16,
        "head_kind": "classification",
        "in_channels": 4,
        "image_size": 32,
        "saliency": {"enabled": True, "source": "vegetation", "backbone": "resnet50", "width": 1.0},
    }
    write_model(folder, {"network": init_variables(net, jax.random.key(0), 4, 32)}, description)
    return folder


def test_a_folder_without_a_saliency_model_is_refused_with_exit_2(tmp_path):
    (tmp_path / "empty").mkdir()
    refused = (
        (tmp_path / "empty", "no model.json"),
        (REPO / "selfcam_jax" / "shipped", "no saliency net"),
        (vegetation_model(tmp_path / "vegetation"), "the vegetation map"),
    )
    for folder, said in refused:
        command = [sys.executable, "-m", "bench.saliency", "--model", str(folder)]
        result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and said in result.stderr, result.stderr
