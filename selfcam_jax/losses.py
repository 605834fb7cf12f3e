"""Loss functions (thesis 4.1.5; docs/networks.md), pure and jit-able, for optax.

Classification: a weighted cross-entropy per head, weights w_k ∝ 1/|y_k| (the
inverse support of class k in the training labels), summed over the six heads.
Regression: L = L1 + 0.125·L2 with L1 the sum of the three direction
cross-entropies and L2 the sum of the three magnitude RMSEs.
Saliency: the PFA edge-hold loss.

Weight normalisation: for each head, ``w_k = N / (K · n_k)`` over the K classes
present in the N training labels (n_k > 0), i.e. the weights are scaled so that
the average weight over the training set is exactly 1 (sum_k n_k·w_k = N). The
weighted loss of a batch is the plain batch mean of ``w_{y_i} · CE_i``, so on
the training distribution it has the scale of an unweighted cross-entropy and
does not depend on which classes a batch happens to hold. A class with no
training example gets the largest weight of the present classes (it is at
least as rare as the rarest one), so it still counts if it shows up elsewhere.
Each head's weights come from that head's own labels (the thesis's tilt
weights were computed from the wrong column).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from selfcam_data.labels import read_labels
from selfcam_jax.binning import DIRECTION_HEADS, HEAD_NAMES, MAGNITUDE_HEADS, BinSpec, encode
from validation.problems import bad_input

REGRESSION_L2_WEIGHT = 0.125  # thesis eq. 4.2
SALIENCY_POSITIVE_WEIGHT = 1.12  # PFA authors' code
EDGE_LOSS_WEIGHT = 0.3  # 0.7 saliency + 0.3 edge
LAPLACE_KERNEL = ((-1.0, -1.0, -1.0), (-1.0, 8.0, -1.0), (-1.0, -1.0, -1.0))
KERAS_EPSILON = 1e-7
RMSE_EPSILON = 1e-12  # keeps the gradient of sqrt finite at a perfect fit

ClassWeights = dict[str, jax.Array]


# ---------------------------------------------------------------- class weights


def inverse_support_weights(labels: np.ndarray, num_classes: int) -> np.ndarray:
    """Weights w_k = N / (K·n_k) for one head's integer labels (see module doc)."""
    labels = np.asarray(labels)
    if labels.size == 0:
        raise ValueError("cannot compute class weights from zero labels")
    if labels.min() < 0 or labels.max() >= num_classes:
        raise ValueError(f"labels must lie in 0..{num_classes - 1}, got {labels.min()}..{labels.max()}")
    counts = np.bincount(labels.ravel(), minlength=num_classes).astype(np.float64)
    present = counts > 0
    weights = np.zeros(num_classes)
    weights[present] = labels.size / (present.sum() * counts[present])
    weights[~present] = weights[present].max()
    return weights.astype(np.float32)


def class_weights(dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, spec: BinSpec = BinSpec()) -> dict[str, np.ndarray]:
    """Per-head class weights from training offsets and zoom steps."""
    targets = encode(np.asarray(dx), np.asarray(dy), np.asarray(dz), spec)
    sizes = spec.num_classes("classification")
    return {name: inverse_support_weights(targets[name], sizes[name]) for name in HEAD_NAMES}


def class_weights_from_csv(path: str | Path, spec: BinSpec = BinSpec(), subset: str = "train") -> dict[str, np.ndarray]:
    """Class weights from a labels CSV (docs/conventions.md, Labels CSV; read and checked by
    ``selfcam_data.labels.read_labels``): the rows of ``subset``, their ``dx``, ``dy``
    and ``zoom`` (the optimal view's level, i.e. the zoom step from the image
    as stored, at level 0)."""
    rows = [row for row in read_labels(path) if row.subset == subset]
    if not rows:
        raise bad_input(path, f"no rows with subset = {subset!r}", key="subset", value=subset)
    return class_weights(
        np.array([r.dx for r in rows]), np.array([r.dy for r in rows]), np.array([r.zoom for r in rows]), spec
    )


# ------------------------------------------------------------ frame-to-action


def weighted_cross_entropy(logits: jax.Array, labels: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """Batch mean of w_{y_i} · (−log softmax(logits_i)[y_i]); unweighted
    without ``weights``."""
    per_example = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    if weights is not None:
        per_example = per_example * jnp.asarray(weights)[labels]
    return jnp.mean(per_example)


def rmse(predicted: jax.Array, target: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.mean(jnp.square(predicted - target)) + RMSE_EPSILON)


def classification_loss(
    outputs: Mapping[str, jax.Array], targets: Mapping[str, jax.Array], weights: Mapping[str, jax.Array] | None = None
) -> jax.Array:
    """Sum over the six heads of their weighted cross-entropies."""
    return sum(
        weighted_cross_entropy(outputs[name], targets[name], None if weights is None else weights[name])
        for name in HEAD_NAMES
    )


def regression_loss(
    outputs: Mapping[str, jax.Array],
    targets: Mapping[str, jax.Array],
    weights: Mapping[str, jax.Array] | None = None,
    l2_weight: float = REGRESSION_L2_WEIGHT,
) -> jax.Array:
    """L1 + 0.125·L2: L1 = the three direction cross-entropies (weighted when
    ``weights`` has direction weights), L2 = the three magnitude RMSEs
    (targets from ``binning.regression_targets``)."""
    l1 = sum(
        weighted_cross_entropy(outputs[name], targets[name], None if weights is None else weights[name])
        for name in DIRECTION_HEADS
    )
    l2 = sum(rmse(outputs[name], targets[name]) for name in MAGNITUDE_HEADS)
    return l1 + l2_weight * l2


# ------------------------------------------------------------------ saliency


def laplacian_edges(maps: jax.Array) -> jax.Array:
    """relu(tanh(Laplacian(maps))) of (N, H, W, 1) maps, zero-padded 'SAME'."""
    kernel = jnp.asarray(LAPLACE_KERNEL, maps.dtype)[:, :, None, None]
    edges = jax.lax.conv_general_dilated(maps, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jax.nn.relu(jnp.tanh(edges))


def weighted_bce_with_logits(logits: jax.Array, targets: jax.Array, positive_weight: float = 1.0) -> jax.Array:
    """Mean of TensorFlow's ``weighted_cross_entropy_with_logits``:
    −(pw·t·log σ(x) + (1−t)·log(1−σ(x)))."""
    log_p, log_not_p = jax.nn.log_sigmoid(logits), jax.nn.log_sigmoid(-logits)
    return jnp.mean(-(positive_weight * targets * log_p + (1.0 - targets) * log_not_p))


def edge_hold_loss(logits: jax.Array, masks: jax.Array) -> jax.Array:
    """PFA loss: 0.7 · weighted BCE (positive weight 1.12) on the saliency
    logits + 0.3 · BCE between the Laplacian edges of the predicted map and of
    the true mask, both (N, H, W, 1), masks in [0, 1]."""
    saliency = weighted_bce_with_logits(logits, masks, SALIENCY_POSITIVE_WEIGHT)
    predicted_edges = jnp.clip(laplacian_edges(jax.nn.sigmoid(logits)), KERAS_EPSILON, 1.0 - KERAS_EPSILON)
    edge_logits = jnp.log(predicted_edges / (1.0 - predicted_edges))
    edges = weighted_bce_with_logits(edge_logits, laplacian_edges(masks))
    return (1.0 - EDGE_LOSS_WEIGHT) * saliency + EDGE_LOSS_WEIGHT * edges
