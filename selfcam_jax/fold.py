"""Frozen BatchNorm folded into the convolution before it, for inference.

In evaluation mode a BatchNorm is a fixed per-channel affine map,
``y = (z − mean) · s + β`` with ``s = γ / √(var + ε)``, applied to the output
``z`` of the convolution before it. Multiplying the conv kernel's output
channels by ``s`` and giving the conv the bias ``β − mean · s`` computes the
same thing in one operation: the activations are written once instead of
twice per layer. ``fold_model`` turns a model and its variables into the
folded variant (``folded=True`` nets: convs with a bias, no BatchNorm, no
``batch_stats``); training always uses the unfolded one.

Pairing: a BatchNorm named ``bn``, ``bn1``, ``downsample_bn``, ``project_bn``
follows the conv named ``conv``, ``conv1``, ``downsample_conv``,
``project_conv`` in the same module; the CPFE's one BatchNorm follows the
concatenation of its four branches, each branch taking its slice of the
channels.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfcam_jax.nets import INPUT_SIZE, SaliencyAugmentedNet
from selfcam_jax.nets.layers import BATCH_NORM_EPSILON
from selfcam_jax.nets.pfa import CPFE_RATES
from selfcam_jax.nets.winograd import winograd_params

Tree = Mapping[str, Any]

# The CPFE's branches in the order it concatenates them.
CPFE_BRANCHES = ("conv1x1", *(f"atrous{rate}" for rate in CPFE_RATES))


def _convs_before(params: Tree, norm: str, where: str) -> tuple[str, ...]:
    """The conv(s) whose output the BatchNorm ``norm`` normalises."""
    if norm == "bn" and CPFE_BRANCHES[0] in params:
        return CPFE_BRANCHES
    conv = norm.replace("bn", "conv")
    if conv not in params or "kernel" not in params[conv]:
        raise ValueError(f"{where}/{norm}: a BatchNorm without the conv {conv!r} it should follow")
    return (conv,)


def _fold_one(conv: Tree, scale: np.ndarray, shift: np.ndarray) -> dict[str, np.ndarray]:
    """One conv (kernel ``(kh, kw, in, out)``) with ``y·scale + shift`` applied to its output channels."""
    kernel = np.asarray(conv["kernel"], np.float64)
    bias = np.asarray(conv.get("bias", np.zeros(kernel.shape[-1])), np.float64)
    return {"kernel": (kernel * scale).astype(np.float32), "bias": (bias * scale + shift).astype(np.float32)}


def _fold_norm(params: dict[str, Any], norm: str, stats: Tree, where: str) -> None:
    """Fold the BatchNorm ``norm`` into its conv(s) in ``params`` (in place) and drop it."""
    affine = params.pop(norm)
    gamma, beta = (np.asarray(affine[key], np.float64) for key in ("scale", "bias"))
    mean, var = (np.asarray(stats[key], np.float64) for key in ("mean", "var"))
    scale = gamma / np.sqrt(var + BATCH_NORM_EPSILON)
    shift = beta - mean * scale
    start = 0
    for conv in _convs_before(params, norm, where):
        end = start + np.shape(params[conv]["kernel"])[-1]
        params[conv] = _fold_one(params[conv], scale[start:end], shift[start:end])
        start = end
    if start != scale.shape[0]:
        raise ValueError(f"{where}/{norm}: {scale.shape[0]} channels, but the conv(s) before it give {start}")


def fold_params(params: Tree, stats: Tree, where: str = "") -> dict[str, Any]:
    """The ``params`` tree with every BatchNorm found in ``stats`` folded
    into its conv; layers without a BatchNorm are copied unchanged."""
    folded = dict(params)
    for name, sub in stats.items():
        if "mean" in sub and "var" in sub:
            _fold_norm(folded, name, sub, where)
        else:
            folded[name] = fold_params(params[name], sub, f"{where}/{name}")
    return folded


def fold_variables(variables: Tree) -> dict[str, Any]:
    """One net's evaluation-mode variables ``{"params", "batch_stats"}`` ->
    the folded net's ``{"params"}``."""
    return {"params": fold_params(variables["params"], variables.get("batch_stats", {}))}


def fold_model(
    model: SaliencyAugmentedNet, variables: Tree, matmul_convs: bool = False
) -> tuple[SaliencyAugmentedNet, dict[str, Any]]:
    """A saliency-augmented model and its variables (``{"network", "saliency"}``)
    -> the folded model and variables, computing the same outputs (to float32
    rounding). ``matmul_convs``: the folded nets compute their convolutions
    as matrix products (``selfcam_jax.nets.matmul_conv``), their 3×3 stride-1
    ones by Winograd's F(2×2, 3×3), whose kernels are transformed here
    (``selfcam_jax.nets.winograd``)."""
    saliency = None
    folded_variables = {}
    if model.saliency is not None:
        saliency, folded_variables["saliency"] = fold_net(model.saliency, variables["saliency"], 3, matmul_convs)
    network, folded_variables["network"] = fold_net(
        model.network, variables["network"], model.in_channels, matmul_convs
    )
    return dataclasses.replace(model, network=network, saliency=saliency), folded_variables


def fold_net(net: Any, variables: Tree, in_channels: int, matmul_convs: bool = False) -> tuple[Any, dict[str, Any]]:
    """One net (``folded`` and ``matmul_convs`` fields) and its evaluation-mode
    variables -> the folded net and its ``{"params"}``, with the kernels of
    its Winograd convolutions transformed where ``matmul_convs``."""
    folded = net.clone(folded=True, matmul_convs=matmul_convs)
    params = fold_variables(variables)["params"]
    if matmul_convs:
        frame = jax.ShapeDtypeStruct((1, INPUT_SIZE, INPUT_SIZE, in_channels), jnp.float32)
        shapes = jax.eval_shape(lambda x: folded.init(jax.random.key(0), x, train=False), frame)["params"]
        params = winograd_params(params, shapes)
    return folded, {"params": params}
