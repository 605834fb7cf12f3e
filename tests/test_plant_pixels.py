"""The plant-pixel classifier: its features, its shipped fit, and the recipe that fits it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench import classical_step
from rig.sim.photo_plants import PhotoPrint
from rig.sim.world import View, World, WorldConfig
from scripts import fit_plant_pixels
from selfcam_jax import load_policy
from selfcam_jax.classical import excess_green, plant_mask, working_copies
from selfcam_jax.plant_pixels import (
    FEATURES,
    SHIPPED_PIXELS,
    PlantPixelsError,
    load_plant_pixels,
    pixel_features,
)

ROSTER = [("A1", -6.0, -20.0), ("A2", 0.0, -20.0), ("A3", 6.0, -20.0)]


def bench_views(kind: str, seed: int) -> list[tuple[np.ndarray, View, World]]:
    """Noisy frames of a bench (photo: of the training sources) at its middle plant, zoom 0, 6 and 12."""
    world = World.for_roster(ROSTER, seed=seed, config=WorldConfig(kind=kind, reference_width=1280))
    pan, tilt = world.centring_pose("A2", 7)
    views = [View(pan, tilt, zoom, 1280, 720) for zoom in (0, 6, 12)]
    return [(world.render(view, 7, np.random.default_rng(seed)), view, world) for view in views]


def test_every_feature_is_one_plane_and_the_zoom_is_the_level_over_the_top_one():
    frame = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    balanced, as_it_came = working_copies(frame)
    features = pixel_features(balanced, as_it_came, zoom_level=8)
    assert features.shape == (90, 160, len(FEATURES)) and features.dtype == np.float32
    assert np.all(features[..., FEATURES.index("zoom level")] == 0.5)
    assert np.isfinite(features).all()


@pytest.mark.parametrize("kind", ["photo", "procedural"])
def test_the_shipped_classifier_tells_a_benchs_plants_from_green_things(kind: str):
    """On benches the recipe did not fit on (its seeds are 1001 and up, 2001
    and up), plant pixels are scored as plants and greenish other pixels
    (pots, props, a tinted bench) mostly not; photo prints of seedling trays,
    which the recipe samples neither way, are left out here too."""
    pixels = load_plant_pixels()
    plant_scores, greenish_scores = [], []
    for seed in (11, 12):
        for frame, view, world in bench_views(kind, seed):
            balanced, as_it_came = working_copies(frame)
            size = balanced.shape[1::-1]
            plant, prints = (
                cv2.resize(mask, size, interpolation=cv2.INTER_AREA) >= 128
                for mask in (world.plants_mask(view, 7), world.visible_mask(view, 7, is_print))
            )
            greenish = (excess_green(balanced) > 0.05) & ~plant & ~prints
            probability = pixels.probability(balanced, as_it_came, view.zoom)
            plant_scores.append(probability[plant].mean())
            greenish_scores.append(probability[greenish].mean())
    assert np.mean(plant_scores) > 0.8 and np.mean(greenish_scores) < 0.3


def is_print(placed) -> bool:
    return isinstance(placed.thing, PhotoPrint)


def test_the_classical_policy_names_the_classifier_in_its_model_id():
    assert load_policy("classical-pixels").model_id == f"classical-{load_plant_pixels().model_id}"
    assert load_policy("classical").model_id == "classical-exg-v6"


def test_the_classifier_needs_the_frame_without_its_balance_too():
    frame = np.zeros((90, 160, 3), np.uint8)
    with pytest.raises(ValueError, match="without its white balance"):
        plant_mask(frame, pixels=load_plant_pixels())


def test_a_missing_or_mismatched_classifier_names_the_file(tmp_path: Path):
    with pytest.raises(PlantPixelsError, match="weights.npz: missing"):
        load_plant_pixels(tmp_path)
    shutil.copytree(SHIPPED_PIXELS, tmp_path / "fit")
    card = json.loads((tmp_path / "fit" / "recipe.json").read_text())
    (tmp_path / "fit" / "recipe.json").write_text(json.dumps(card | {"features": card["features"][:-1]}))
    with pytest.raises(PlantPixelsError, match="recipe.json: 'features'"):
        load_plant_pixels(tmp_path / "fit")


def test_the_recipe_fits_a_classifier_that_loads_and_scores_its_held_out_world(tmp_path: Path, capsys):
    out = tmp_path / "pixels"
    fit_plant_pixels.main(
        ["--photo-seeds", "1001-1002", "--held-out", "1", "--procedural-seeds", "2001", "--epochs", "1",
         "--views-sample", "200", "100", "50", "--workers", "1", "--out", str(out)]
    )  # fmt: skip
    pixels = load_plant_pixels(out)
    recipe = json.loads((out / "recipe.json").read_text())["recipe"]
    assert recipe["photo seeds fitted"] == [1001, 1001] and recipe["photo seeds held out"] == [1002, 1002]
    assert recipe["procedural seeds held out"] == []
    assert 0 < recipe["held-out sampled-pixel scores"]["faint recall"] <= 1
    assert pixels.weights[0].shape == (len(FEATURES), 64)
    assert sorted(path.name for path in out.iterdir()) == ["recipe.json", "weights.npz"]  # no temporary file left


def test_the_recipe_refuses_to_hold_out_every_seed(capsys):
    with pytest.raises(SystemExit) as stop:
        fit_plant_pixels.main(["--photo-seeds", "1001-1002", "--held-out", "2", "--epochs", "0"])
    assert stop.value.code == 2
    error = capsys.readouterr().err
    assert "--held-out 2" in error and "--epochs 0" in error


def test_the_step_bench_times_both_policies_on_the_same_frames(capsys):
    classical_step.main(["--frames", "2", "--rounds", "1", "--size", "320x180"])
    printed = capsys.readouterr().out
    rows = [line for line in printed.splitlines() if line.startswith("| classical")]
    assert [row.split("|")[1].strip() for row in rows] == ["classical", "classical-pixels"]
    assert all(row.split("|")[2].strip() == "2" for row in rows)
    ratio = float(printed.rsplit(":", 1)[1])
    plain, fitted = (float(row.split("|")[3]) for row in rows)
    # each printed to 0.1 ms and the ratio to 0.01: the ratio of the medians within those roundings
    assert (fitted - 0.05) / (plain + 0.05) - 0.005 <= ratio <= (fitted + 0.05) / (plain - 0.05) + 0.005
