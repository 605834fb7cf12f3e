"""Evaluation metrics (thesis 4.3) against numbers worked out by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

from selfcam_jax.evaluate import Predictions, confusion, direction_metrics, markdown, report, write_report


def one_hot_logits(classes: list[int], size: int) -> np.ndarray:
    logits = np.full((len(classes), size), -5.0, np.float32)
    logits[np.arange(len(classes)), classes] = 5.0
    return logits


def outputs_for(pan_dir, tilt_dir, zoom_dir, pan_mag, tilt_mag, zoom_mag) -> dict:
    return {
        "pan_dir": one_hot_logits(pan_dir, 3),
        "tilt_dir": one_hot_logits(tilt_dir, 3),
        "zoom_dir": one_hot_logits(zoom_dir, 3),
        "pan_mag": one_hot_logits(pan_mag, 30),
        "tilt_mag": one_hot_logits(tilt_mag, 15),
        "zoom_mag": one_hot_logits(zoom_mag, 17),
    }


@pytest.fixture
def predictions() -> Predictions:
    # Truth: four frames. dx 0.5 -> pan positive, bin 15; dy -0.2 -> tilt negative, bin 3.
    dx = np.array([0.5, -0.5, 0.0, 0.5], np.float32)
    dy = np.array([-0.2, 0.0, 0.6, 0.3], np.float32)
    dz = np.array([0, 3, -2, 0], np.int32)
    # Frame 0: both right. Frame 1: pan right, tilt wrong. Frame 2: both wrong. Frame 3: tilt right only.
    outputs = outputs_for(
        pan_dir=[2, 0, 2, 0],
        tilt_dir=[0, 2, 1, 2],
        zoom_dir=[1, 2, 1, 1],
        pan_mag=[15, 14, 5, 15],
        tilt_mag=[3, 1, 0, 4],
        zoom_mag=[0, 3, 0, 0],
    )
    return Predictions.from_outputs(outputs, dx, dy, dz, np.array([True, True, False, False]), "classification")


def test_table_row_numbers_by_hand(predictions):
    m = direction_metrics(predictions)
    assert m["images"] == 4
    assert m["model_accuracy"] == 0.75  # frames 0, 1, 3 have at least one axis right
    assert m["x_accuracy"] == 0.5 and m["y_accuracy"] == 0.5
    assert m["both_accuracy"] == 0.25
    # signed bins, predicted vs true: pan (15, -14, 5, -15) vs (15, -15, 0, 15)
    assert m["x_mag_rmse"] == pytest.approx(np.sqrt((0 + 1 + 25 + 900) / 4))
    # tilt: predicted (-3, 1, 0, 4) vs true (-3, 0, 9, 4)
    assert m["y_mag_rmse"] == pytest.approx(np.sqrt((0 + 1 + 81 + 0) / 4))
    # zoom: predicted (0, 3, 0, 0) vs true (0, 3, -2, 0)
    assert m["zoom_rmse"] == pytest.approx(1.0)
    assert m["saliency_produced"] == 0.5


def test_saliency_split_and_confusion(predictions):
    result = report(predictions, {"plants": np.array([True, False, True, False])}, 0.01, {"name": "m"})
    assert result["by_saliency"]["saliency map produced"]["model_accuracy"] == 1.0
    assert result["by_saliency"]["no saliency map"]["model_accuracy"] == 0.5
    assert result["by_subset"]["plants"]["images"] == 2
    # pan truth classes (2, 0, 1, 2), predicted (2, 0, 2, 0)
    assert confusion(predictions, "pan_dir") == [[1, 0, 0], [0, 0, 1], [1, 0, 1]]
    assert sum(map(sum, result["confusion"]["tilt_dir"])) == 4


def test_regression_magnitudes_are_binned(predictions):
    outputs = outputs_for([2], [1], [1], [0], [0], [0])
    outputs.update(
        pan_mag=np.array([0.51], np.float32), tilt_mag=np.array([0.0], np.float32), zoom_mag=np.array([0.2], np.float32)
    )
    p = Predictions.from_outputs(
        outputs, np.array([0.5]), np.array([0.0]), np.array([0]), np.array([True]), "regression"
    )
    assert p.predicted["pan_mag"][0] == 15
    assert direction_metrics(p)["x_mag_rmse"] == 0.0


def test_reports_are_written_in_both_forms(predictions, tmp_path):
    result = report(predictions, {}, 0.02, {"name": "tiny", "arch": "resnet18", "saliency": True})
    json_path, md_path = write_report(result, tmp_path / "eval")
    assert json.loads(json_path.read_text())["all"]["model_accuracy"] == 0.75
    text = md_path.read_text()
    assert "| resnet18 | yes | no | 4 | 75.0% | 50.0% | 50.0% |" in text
    assert "**pan_dir**" in text and markdown(result) in text


def test_the_policy_is_timed_with_each_frame_s_zoom_level_as_the_night_calls_it():
    from selfcam_jax.evaluate import time_policy

    calls = []
    frames = [np.zeros((9, 16, 3), np.uint8)] * 3
    assert time_policy(lambda frame, level: calls.append(level), frames, [4, 0, 16]) >= 0
    assert calls == [4, 4, 0, 16]  # one warm-up call, then each frame with its level


def test_the_shipped_recipe_records_every_setting_that_is_not_the_default(tmp_path):
    import importlib.util
    from pathlib import Path

    from selfcam_data.synth_recipe import SynthRecipe

    spec = importlib.util.spec_from_file_location("ship_model", Path(__file__).parents[1] / "scripts/ship_model.py")
    ship_model = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ship_model)
    data = tmp_path / "lab"
    data.mkdir()
    made = SynthRecipe(images=700, seed=3, width=320, height=180, world="mixed", subjects="plants").to_json()
    (data / "recipe.json").write_text(json.dumps(made))
    synth, train = ship_model.recipe(data, tmp_path / "run", Path("configs/train/shipped.toml"))["commands"]
    assert synth == (
        f"selfcam synth --out {data} --images 700 --seed 3 --width 320 --height 180 --world mixed --subjects plants"
    )
    assert train == f"selfcam train --config configs/train/shipped.toml --labels {data}/labels.csv --out {tmp_path}/run"


def test_accuracy_by_offset_shows_where_the_policy_says_none(predictions):
    # |dx| (0.5, 0.5, 0, 0.5): pan right on frames 0 and 1 of the three out past 0.4, and
    # frame 2 (centred) called positive; |dy| (0.2, 0, 0.6, 0.3): frame 2 called "none" at 0.6.
    rows = {row["from"]: row for row in report(predictions, {}, 0.0, {})["by_offset"]}
    assert rows[0.0]["x_images"] == 1 and rows[0.0]["x_accuracy"] == 0.0 and rows[0.0]["x_says_none"] == 0.0
    assert rows[0.4]["x_images"] == 3 and rows[0.4]["x_accuracy"] == pytest.approx(2 / 3)
    assert rows[0.4]["y_images"] == 1 and rows[0.4]["y_says_none"] == 1.0 and rows[0.4]["y_accuracy"] == 0.0
    assert rows[0.2]["y_images"] == 2 and rows[0.2]["y_accuracy"] == 1.0
    assert rows[0.1]["x_images"] == 0 and rows[0.1]["x_accuracy"] is None
    assert "| 0.4 and more | 3 | 67% | 0% | 1 | 0% | 100% |" in markdown(report(predictions, {}, 0.0, {}))
