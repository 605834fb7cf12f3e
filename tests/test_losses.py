"""Losses against hand-computed values (thesis 4.1.5)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from selfcam_data.labels import LabelRow, write_labels
from selfcam_jax.binning import HEAD_NAMES, BinSpec, encode, regression_targets
from selfcam_jax.losses import (
    class_weights,
    class_weights_from_csv,
    classification_loss,
    edge_hold_loss,
    inverse_support_weights,
    regression_loss,
    weighted_cross_entropy,
)
from validation.problems import BadInput


def test_inverse_support_weights_by_hand():
    # Supports 3, 1, 0 of N = 4 labels over K_present = 2 classes.
    weights = inverse_support_weights(np.array([0, 0, 0, 1]), 3)
    np.testing.assert_allclose(weights, [4 / (2 * 3), 4 / (2 * 1), 2.0], rtol=1e-6)
    # Normalised: the mean weight over the training labels is 1.
    assert np.mean(weights[[0, 0, 0, 1]]) == pytest.approx(1.0)


def test_inverse_support_weights_reject_bad_labels():
    with pytest.raises(ValueError, match="0..2"):
        inverse_support_weights(np.array([0, 3]), 3)
    with pytest.raises(ValueError, match="zero labels"):
        inverse_support_weights(np.array([], int), 3)


def test_each_head_is_weighted_by_its_own_labels():
    rng = np.random.default_rng(1)
    dx, dy = rng.uniform(-1, 1, 500), rng.uniform(-0.3, 0.3, 500)
    dz = rng.integers(-3, 8, 500)
    weights = class_weights(dx, dy, dz)
    targets = encode(dx, dy, dz)
    sizes = BinSpec().num_classes()
    for name in HEAD_NAMES:
        np.testing.assert_allclose(weights[name], inverse_support_weights(targets[name], sizes[name]))
        assert np.mean(weights[name][targets[name]]) == pytest.approx(1.0, rel=1e-5)
    # dy only spans |dy| < 0.3: tilt bins 5..14 are empty and get the top weight,
    # which a tilt computed from the pan column would not show.
    assert np.all(weights["tilt_mag"][5:] == weights["tilt_mag"].max())
    assert not np.allclose(weights["tilt_dir"], weights["pan_dir"])


def label_row(index: int, dx: float, dy: float, zoom: int, subset: str) -> LabelRow:
    return LabelRow(
        image=f"img{index}.png",
        object_id=f"obj{index % 3}",
        scene_id="s1",
        subset=subset,
        is_plant=False,
        x_px=dx * 320,
        y_px=dy * 240,
        dx=dx,
        dy=dy,
        zoom=zoom,
        width=640,
        height=480,
        source="rig",
    )


def test_weights_from_a_labels_csv_equal_the_array_form(tmp_path):
    rows = [
        label_row(i, dx, dy, z, s)
        for i, (dx, dy, z, s) in enumerate(
            [(0.5, -0.25, 3, "train"), (0.0, 0.0, 0, "train"), (-0.75, 0.5, 5, "train"), (0.25, 0.25, 2, "val")]
        )
    ]
    path = tmp_path / "labels.csv"
    write_labels(path, rows)
    from_csv = class_weights_from_csv(path)
    expected = class_weights(np.array([0.5, 0.0, -0.75]), np.array([-0.25, 0.0, 0.5]), np.array([3, 0, 5]))
    for name in HEAD_NAMES:
        np.testing.assert_allclose(from_csv[name], expected[name], err_msg=name)
    with pytest.raises(BadInput, match="subset"):
        class_weights_from_csv(path, subset="test")


def test_weighted_cross_entropy_by_hand():
    logits = jnp.array([[0.0, math.log(3.0)], [0.0, math.log(3.0)]])  # softmax = (1/4, 3/4)
    labels = jnp.array([0, 1])
    weights = jnp.array([2.0, 0.5])
    expected = (2.0 * math.log(4.0) + 0.5 * math.log(4.0 / 3.0)) / 2
    assert float(weighted_cross_entropy(logits, labels, weights)) == pytest.approx(expected, rel=1e-6)
    unweighted = (math.log(4.0) + math.log(4.0 / 3.0)) / 2
    assert float(weighted_cross_entropy(logits, labels)) == pytest.approx(unweighted, rel=1e-6)


def uniform_outputs(batch: int, head_kind: str = "classification") -> dict[str, jax.Array]:
    sizes = BinSpec().num_classes(head_kind)
    return {name: (jnp.zeros((batch, size)) if size > 1 else jnp.zeros(batch)) for name, size in sizes.items()}


def test_classification_loss_sums_six_heads():
    # Uniform logits: each head's CE is log(K); weights of 1 change nothing.
    targets = encode(np.array([0.5, -0.2]), np.array([0.1, 0.0]), np.array([2, 0]))
    expected = 3 * math.log(3) + math.log(30) + math.log(15) + math.log(17)
    assert float(classification_loss(uniform_outputs(2), targets)) == pytest.approx(expected, rel=1e-6)
    weights = {name: jnp.full(size, 2.0) for name, size in BinSpec().num_classes().items()}
    assert float(classification_loss(uniform_outputs(2), targets, weights)) == pytest.approx(2 * expected, rel=1e-6)


def test_regression_loss_by_hand():
    targets = regression_targets(np.array([0.5, -0.1]), np.array([0.2, 0.4]), np.array([2, -4]))
    outputs = uniform_outputs(2, "regression")  # direction CE = log 3 each, magnitudes 0
    outputs["pan_mag"] = jnp.array([0.3, 0.1])  # errors 0.2, 0.0
    l1 = 3 * math.log(3)
    rmse_pan = math.sqrt((0.2**2 + 0.0) / 2)
    rmse_tilt = math.sqrt((0.2**2 + 0.4**2) / 2)
    rmse_zoom = math.sqrt((2**2 + 4**2) / 2)
    expected = l1 + 0.125 * (rmse_pan + rmse_tilt + rmse_zoom)
    assert float(regression_loss(outputs, targets)) == pytest.approx(expected, rel=1e-5)


def test_regression_gradient_is_finite_at_a_perfect_fit():
    targets = regression_targets(np.array([0.5]), np.array([0.2]), np.array([2]))
    outputs = uniform_outputs(1, "regression")
    outputs.update(pan_mag=jnp.array([0.5]), tilt_mag=jnp.array([0.2]), zoom_mag=jnp.array([2.0]))
    grads = jax.grad(regression_loss)(outputs, targets)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads.values())


def test_losses_train_with_optax():
    # A linear model on fixed features learns the targets: the loss is a
    # differentiable pure function optax can minimise.
    rng = np.random.default_rng(0)
    features = jnp.asarray(rng.normal(size=(8, 5)), jnp.float32)
    targets = encode(rng.uniform(-1, 1, 8), rng.uniform(-1, 1, 8), rng.integers(-3, 4, 8))
    sizes = BinSpec().num_classes()
    params = {name: jnp.zeros((5, size)) for name, size in sizes.items()}

    def loss(p):
        return classification_loss({n: features @ w for n, w in p.items()}, targets)

    optimiser = optax.sgd(0.5, momentum=0.5)

    @jax.jit
    def step(p, state):
        updates, state = optimiser.update(jax.grad(loss)(p), state)
        return optax.apply_updates(p, updates), state

    start, state = float(loss(params)), optimiser.init(params)
    for _ in range(50):
        params, state = step(params, state)
    assert float(loss(params)) < 0.5 * start


def test_edge_hold_loss_by_hand():
    # Logits 0 (map 0.5 everywhere) against an empty 3×3 mask.
    logits, mask = jnp.zeros((1, 3, 3, 1)), jnp.zeros((1, 3, 3, 1))
    saliency = math.log(2.0)  # −log(1 − σ(0)); the positive weight multiplies nothing
    # Zero-padded Laplacian of a constant 0.5: corners 8·0.5 − 3·0.5 = 2.5,
    # edge middles 8·0.5 − 5·0.5 = 1.5, centre 0 (clipped to 1e-7).
    corner, edge = math.tanh(2.5), math.tanh(1.5)
    edges = (4 * -math.log(1 - corner) + 4 * -math.log(1 - edge) + -math.log(1 - 1e-7)) / 9
    expected = 0.7 * saliency + 0.3 * edges
    assert float(edge_hold_loss(logits, mask)) == pytest.approx(expected, rel=1e-4)


def bce(target: float, p: float) -> float:
    return -(target * math.log(p) + (1 - target) * math.log(1 - p))


def test_edge_hold_loss_on_a_full_mask_by_hand():
    # Logits 0 against a 3×3 mask of ones: the positive weight 1.12 applies.
    logits, mask = jnp.zeros((1, 3, 3, 1)), jnp.ones((1, 3, 3, 1))
    saliency = 1.12 * math.log(2.0)
    # True edges: Laplacian of 1 → corners 5, edge middles 3, centre 0;
    # predicted: of 0.5 → 2.5, 1.5, 0 (clipped to 1e-7); both through relu∘tanh.
    pairs = [(math.tanh(5.0), math.tanh(2.5))] * 4 + [(math.tanh(3.0), math.tanh(1.5))] * 4 + [(0.0, 1e-7)]
    edges = sum(bce(t, p) for t, p in pairs) / 9
    expected = 0.7 * saliency + 0.3 * edges
    assert float(edge_hold_loss(logits, mask)) == pytest.approx(expected, rel=1e-4)
