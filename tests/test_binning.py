"""Offsets <-> (direction, bin) (docs/conventions.md, Bins and heads): known values, round trips, dead-bands
from configuration, NumPy and JAX (jit) giving the same answers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfcam_jax.action import Action, DeadBands
from selfcam_jax.binning import (
    DIR_NEGATIVE,
    DIR_NONE,
    DIR_POSITIVE,
    BinSpec,
    actions_from_outputs,
    decode,
    decode_outputs,
    encode,
    regression_targets,
)

BINS = BinSpec()


def test_head_sizes_follow_spec():
    assert BINS.num_classes() == {
        "pan_dir": 3,
        "tilt_dir": 3,
        "zoom_dir": 3,
        "pan_mag": 30,
        "tilt_mag": 15,
        "zoom_mag": 17,
    }
    assert BINS.num_classes("regression")["pan_mag"] == 1
    with pytest.raises(ValueError, match="head_kind"):
        BINS.num_classes("ordinal")


@pytest.mark.parametrize(
    "dx, direction, bin_",
    [
        (0.0, DIR_NONE, 0),
        (0.016, DIR_NONE, 0),
        (-0.016, DIR_NONE, 0),
        (0.017, DIR_POSITIVE, 0),
        (-0.034, DIR_NEGATIVE, 1),
        (0.5, DIR_POSITIVE, 15),
        (-0.999, DIR_NEGATIVE, 29),
        (1.0, DIR_POSITIVE, 29),
        (1.3, DIR_POSITIVE, 29),
    ],
)
def test_pan_known_values(dx, direction, bin_):
    targets = encode(np.array([dx]), np.zeros(1), np.zeros(1))
    assert (targets["pan_dir"][0], targets["pan_mag"][0]) == (direction, bin_)


@pytest.mark.parametrize(
    "dy, direction, bin_",
    [
        (0.033, DIR_NONE, 0),
        (0.034, DIR_POSITIVE, 0),
        (-0.07, DIR_NEGATIVE, 1),
        (0.5, DIR_POSITIVE, 7),
        (-1.0, DIR_NEGATIVE, 14),
    ],
)
def test_tilt_known_values(dy, direction, bin_):
    targets = encode(np.zeros(1), np.array([dy]), np.zeros(1))
    assert (targets["tilt_dir"][0], targets["tilt_mag"][0]) == (direction, bin_)


def test_zoom_is_one_class_per_step():
    dz = np.arange(-16, 17)
    targets = encode(np.zeros_like(dz, float), np.zeros_like(dz, float), dz)
    np.testing.assert_array_equal(targets["zoom_mag"], np.abs(dz))
    np.testing.assert_array_equal(targets["zoom_dir"], np.sign(dz) + 1)
    assert decode(targets)[2].tolist() == dz.tolist()


def test_offsets_round_trip_within_half_a_bin():
    values = np.linspace(-1.0, 1.0, 2001)
    dx, dy, _ = decode(encode(values, values, np.zeros_like(values)))
    assert np.max(np.abs(dx - values)) <= 0.5 / 30 + 1e-6
    assert np.max(np.abs(dy - values)) <= 0.5 / 15 + 1e-6
    # A move keeps its sign; only dead-band values decode to "stay".
    np.testing.assert_array_equal(np.sign(dx), np.where(np.abs(values) < 1 / 60, 0, np.sign(values)))
    np.testing.assert_array_equal(np.sign(dy), np.where(np.abs(values) < 1 / 30, 0, np.sign(values)))


def test_every_bin_round_trips_through_its_centre():
    for sign in (DIR_NEGATIVE, DIR_POSITIVE):
        bins = np.arange(30)
        targets = {
            "pan_dir": np.full(30, sign),
            "pan_mag": bins,
            "tilt_dir": np.full(30, sign),
            "tilt_mag": bins % 15,
            # dz = 0 is "none" itself, so a zoom move has at least one step.
            "zoom_dir": np.full(30, sign),
            "zoom_mag": 1 + bins % 16,
        }
        again = encode(*decode(targets))
        for name, value in targets.items():
            np.testing.assert_array_equal(again[name], value, err_msg=name)


def test_dead_bands_come_from_configuration():
    wide = BinSpec(dead_bands=DeadBands(x=0.1, y=0.2, zoom=1))
    targets = encode(np.array([0.09, 0.11]), np.array([0.19, -0.21]), np.array([1, -2]), wide)
    assert targets["pan_dir"].tolist() == [DIR_NONE, DIR_POSITIVE]
    assert targets["tilt_dir"].tolist() == [DIR_NONE, DIR_NEGATIVE]
    assert targets["zoom_dir"].tolist() == [DIR_NONE, DIR_NEGATIVE]
    dx, dy, dz = decode(targets, wide)
    assert dx.tolist() == [0.0, pytest.approx(3.5 / 30)]
    assert dz.tolist() == [0, -2]


def test_jax_and_numpy_agree_also_under_jit():
    rng = np.random.default_rng(0)
    dx, dy = rng.uniform(-1, 1, 64), rng.uniform(-1, 1, 64)
    dz = rng.integers(-16, 17, 64)
    expected = encode(dx, dy, dz)
    traced = jax.jit(encode)(jnp.asarray(dx), jnp.asarray(dy), jnp.asarray(dz))
    for name in expected:
        assert isinstance(traced[name], jax.Array)
        np.testing.assert_array_equal(np.asarray(traced[name]), expected[name], err_msg=name)
    np.testing.assert_allclose(np.asarray(jax.jit(decode)(traced)[0]), decode(expected)[0], rtol=1e-6)


def test_nan_offsets_are_rejected():
    with pytest.raises(ValueError, match="dx"):
        encode(np.array([np.nan]), np.zeros(1), np.zeros(1))


def test_regression_targets_are_magnitudes():
    targets = regression_targets(np.array([-0.25]), np.array([0.5]), np.array([-3]))
    assert targets["pan_dir"][0] == DIR_NEGATIVE and targets["pan_mag"][0] == pytest.approx(0.25)
    assert targets["tilt_mag"][0] == pytest.approx(0.5) and targets["zoom_mag"][0] == 3.0
    dx, dy, dz = decode(targets, head_kind="regression")
    assert (dx[0], dy[0], dz[0]) == (pytest.approx(-0.25), pytest.approx(0.5), -3)


def one_hot_logits(index: int, size: int) -> np.ndarray:
    return np.eye(size, dtype=np.float32)[None, index] * 5.0


def test_head_outputs_decode_to_offsets_and_actions():
    outputs = {
        "pan_dir": one_hot_logits(DIR_POSITIVE, 3),
        "pan_mag": one_hot_logits(0, 30),
        "tilt_dir": one_hot_logits(DIR_NONE, 3),
        "tilt_mag": one_hot_logits(4, 15),
        "zoom_dir": one_hot_logits(DIR_NEGATIVE, 3),
        "zoom_mag": one_hot_logits(2, 17),
    }
    dx, dy, dz = decode_outputs(outputs)
    assert (dx[0], dy[0], dz[0]) == (pytest.approx(1 / 60), 0.0, -2)
    (action,) = actions_from_outputs(outputs)
    # The network said "pan right by bin 0": that stays a move even though its
    # centre (1/60) sits on the dead-band edge.
    assert (action.pan_dir, action.tilt_dir, action.zoom_dir) == (1, 0, -1)
    assert action.dx == pytest.approx(1 / 60) and action.dz == -2 and not action.converged


def test_regression_outputs_decode_clipped():
    outputs = {
        "pan_dir": one_hot_logits(DIR_NEGATIVE, 3),
        "pan_mag": np.array([1.7]),
        "tilt_dir": one_hot_logits(DIR_POSITIVE, 3),
        "tilt_mag": np.array([0.25]),
        "zoom_dir": one_hot_logits(DIR_POSITIVE, 3),
        "zoom_mag": np.array([2.6]),
    }
    dx, dy, dz = decode_outputs(outputs, head_kind="regression")
    assert (dx[0], dy[0], dz[0]) == (-1.0, 0.25, 3)


@pytest.mark.parametrize(
    "pan_bin, tilt_bin, zoom_step, settled",
    [(0, 0, 0, True), (0, 0, 1, True), (1, 0, 0, False), (0, 1, 0, False), (0, 0, 2, False)],
)
def test_the_learned_policy_settles_inside_the_first_magnitude_bin(pan_bin, tilt_bin, zoom_step, settled):
    """A move the net proposes in its first bin (it cannot resolve finer) is
    "no movement" for the learned policy; one bin further it moves."""
    from selfcam_jax.decode import policy_actions

    logits = {name: np.full((1, size), -9.0) for name, size in BINS.num_classes().items()}
    for head, index in (
        ("pan_dir", DIR_POSITIVE),
        ("tilt_dir", DIR_NEGATIVE),
        ("zoom_dir", DIR_POSITIVE),
        ("pan_mag", pan_bin),
        ("tilt_mag", tilt_bin),
        ("zoom_mag", zoom_step),
    ):
        logits[head][0, index] = 9.0
    (action,) = policy_actions(logits, BINS, "classification")
    assert action.converged == settled
    assert (action.pan_dir == 0) == (pan_bin == 0) and (action.tilt_dir == 0) == (tilt_bin == 0)


@pytest.mark.parametrize(
    "level, dz, reachable", [(16, 3, 0), (15, 3, 0), (14, 3, 2), (2, -5, -2), (0, -1, 0), (8, 4, 4), (8, -4, -4)]
)
def test_the_learned_policy_never_asks_for_zoom_past_the_last_level(level, dz, reachable):
    """A zoom step is cut to the levels there are (a cut step of one level is
    inside the zoom dead-band), so a plant at the end of the range with pan
    and tilt settled converges instead of asking for zoom forever."""
    from selfcam_jax.decode import SETTLE_BANDS, within_zoom_range

    action = within_zoom_range(Action.from_offsets(0.0, 0.0, dz, SETTLE_BANDS), level)
    assert action.dz == reachable
    assert action.converged == (reachable == 0)
