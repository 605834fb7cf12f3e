"""The shipped learned policy (docs/conventions.md, Public contracts): loads with no arguments, takes any
frame size, drives `selfcam predict` and a simulated night."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from tiny_dataset import draw_frame, make_dataset

from scheduler.cli import main
from selfcam_jax import Action, load_policy
from selfcam_jax.learned import LearnedPolicy
from selfcam_jax.policy import SHIPPED_MODEL_DIR

pytestmark = pytest.mark.skipif(
    not (SHIPPED_MODEL_DIR / "model.json").is_file(), reason="no model shipped in selfcam_jax/shipped/ yet"
)


@pytest.fixture(scope="module")
def policy() -> LearnedPolicy:
    return load_policy()


def test_the_shipped_model_loads_with_no_arguments(policy):
    assert isinstance(policy, LearnedPolicy)
    assert policy.name == "learned" and policy.model_id
    description = json.loads((SHIPPED_MODEL_DIR / "model.json").read_text())
    assert policy.model_id == description["model_id"]


@pytest.mark.parametrize("shape", [(1080, 1920), (180, 320), (333, 500), (480, 480)])
def test_any_frame_size_gives_an_action(policy, shape):
    frame, _ = draw_frame(np.random.default_rng(0), shape[1], shape[0], 0.4, -0.2, shape[0] // 8, True)
    action = policy(frame, zoom_level=3)
    assert isinstance(action, Action)
    assert action.pan_dir in (-1, 0, 1) and action.tilt_dir in (-1, 0, 1) and action.zoom_dir in (-1, 0, 1)
    assert -1.0 <= action.dx <= 1.0 and -1.0 <= action.dy <= 1.0 and -16 <= action.dz <= 16
    assert action.converged == (action.pan_dir == action.tilt_dir == action.zoom_dir == 0)


def test_zoom_steps_stay_inside_the_levels_the_rig_has(policy):
    """A small plant in the middle asks for zoom; at level 16 there is none
    left to give, and from level 14 at most two levels."""
    frame, _ = draw_frame(np.random.default_rng(1), 320, 180, 0.0, 0.0, 12, True)
    asked = policy(frame, zoom_level=0).dz
    assert asked > 2, "the test frame should ask for a large zoom in"
    assert policy(frame, zoom_level=16).dz == 0
    assert 0 <= policy(frame, zoom_level=14).dz <= 2


def test_the_policy_is_mirror_symmetric(policy):
    """It averages each frame with its mirror image, so a mirrored frame gets
    exactly the mirrored action: pan negated, tilt and zoom the same."""
    for seed in range(4):
        frame, _ = draw_frame(np.random.default_rng(seed), 320, 180, 0.3 - 0.2 * seed, 0.1, 15, seed % 2 == 0)
        action, mirrored = policy(frame, zoom_level=2), policy(np.ascontiguousarray(frame[:, ::-1]), zoom_level=2)
        assert (mirrored.pan_dir, mirrored.dx) == (-action.pan_dir, pytest.approx(-action.dx))
        assert (mirrored.tilt_dir, mirrored.dy, mirrored.zoom_dir, mirrored.dz) == (
            action.tilt_dir,
            pytest.approx(action.dy),
            action.zoom_dir,
            action.dz,
        )


def test_mirror_averaging_reads_the_mirror_back_through_the_flip():
    from selfcam_jax.decode import mirror_averaged

    logits = {
        "pan_dir": np.array([[2.0, 0.0, -1.0], [-1.0, 0.0, 2.0]]),  # mirror: the same, flipped
        "tilt_dir": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 3.0]]),
        "pan_mag": np.array([[1.0, 0.0], [1.0, 0.0]]),
    }
    averaged = mirror_averaged(logits, "classification")

    def softmax(z):
        return np.exp(z) / np.exp(z).sum()

    np.testing.assert_allclose(np.exp(averaged["pan_dir"][0]), softmax(logits["pan_dir"][0]))
    np.testing.assert_allclose(
        np.exp(averaged["tilt_dir"][0]), (softmax(logits["tilt_dir"][0]) + softmax(logits["tilt_dir"][1])) / 2
    )
    regression = mirror_averaged({"pan_mag": np.array([0.2, 0.4])}, "regression")
    np.testing.assert_allclose(regression["pan_mag"], [0.3])


def test_a_batch_decides_as_the_policy_does_frame_by_frame(policy):
    """``decide_batch`` (what ``selfcam eval`` scores) gives each frame the
    Action the night's one-frame call gives it, zoom-range cut included."""
    rng = np.random.default_rng(5)
    frames = [draw_frame(rng, 320, 180, float(dx), float(dy), 14, True)[0] for dx, dy in rng.uniform(-0.6, 0.6, (5, 2))]
    levels = [0, 3, 16, None, 9]
    actions, outputs, produced, _ = policy.decide_batch(frames, levels)
    assert actions == [policy(frame, zoom_level=level) for frame, level in zip(frames, levels)]
    assert len(produced) == 5 and all(len(value) == 5 for value in outputs.values())


def test_eval_scores_the_policy_with_the_network_beside_it(policy, tmp_path):
    from selfcam_jax.evaluate import evaluate_policy, markdown

    labels = make_dataset(tmp_path, objects=4, views=3, width=160, height=90, test_objects=2)
    result = evaluate_policy(policy, labels, "test", batch_size=4, timing_frames=1, quiet=True)
    assert result["all"]["images"] == result["network"]["images"] == 6
    assert "network (raw heads, no mirror, no settling)" in markdown(result)


def test_loading_a_policy_does_not_import_training():
    import subprocess
    import sys

    check = "import selfcam_jax, sys; selfcam_jax.load_policy(); print('selfcam_jax.train' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


def test_bad_frames_are_refused(policy):
    with pytest.raises(ValueError, match="uint8 BGR"):
        policy(np.zeros((10, 10), np.uint8))


def test_a_folder_without_a_model_is_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a trained model"):
        load_policy(tmp_path)


def test_predict_prints_the_action_and_draws_it(tmp_path, capsys):
    image = tmp_path / "photo.jpg"
    frame, _ = draw_frame(np.random.default_rng(1), 400, 300, -0.5, 0.3, 30, True)
    cv2.imwrite(str(image), frame)
    out = tmp_path / "drawn.png"
    assert main(["predict", str(image), "--out", str(out), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["policy"] == "learned" and set(printed) >= {"dx", "dy", "dz", "converged"}
    drawn = cv2.imread(str(out))
    assert drawn.shape == frame.shape and not np.array_equal(drawn, frame)


def test_predict_on_a_missing_image_is_bad_input(tmp_path, capsys):
    assert main(["predict", str(tmp_path / "none.png")]) == 2
    assert "image not found" in capsys.readouterr().err


@pytest.mark.slow
def test_a_night_with_the_learned_policy(sim_site, tmp_path):
    out = tmp_path / "captures"
    assert (
        main(
            [
                "night",
                "--site",
                str(sim_site),
                "--out",
                str(out),
                "--day",
                "7",
                "--quiet",
                "--policy",
                "learned",
                "--max-steps",
                "4",
            ]
        )
        == 0
    )
    sidecars = [json.loads(p.read_text()) for p in out.glob("*/*.json")]
    assert len(sidecars) == 3
    assert {s["policy"] for s in sidecars} == {"learned"}
    assert {s["model_id"] for s in sidecars} == {load_policy().model_id}


def test_rig_frames_are_brought_to_the_training_images_sharpness():
    """At zoom level n a training frame is a (1 − n/20) crop of a
    source_width-wide image; a rig frame at level n is first brought to that
    many pixels across, then to the net's input."""
    from selfcam_jax.learned import resize_frame

    frame = np.random.default_rng(3).integers(0, 256, (1080, 1920, 3), np.uint8)
    as_trained = resize_frame(frame, 32, zoom_level=10, source_width=320)
    softened = cv2.resize(frame, (160, 90), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(as_trained, cv2.resize(softened, (32, 32), interpolation=cv2.INTER_AREA))
    direct = cv2.resize(frame, (32, 32), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(resize_frame(frame, 32), direct)
    np.testing.assert_array_equal(
        resize_frame(frame[:100, :150], 32, 10, 320),
        cv2.resize(frame[:100, :150], (32, 32), interpolation=cv2.INTER_AREA),
    )
