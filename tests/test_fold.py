"""BatchNorm folded into the convolutions (selfcam_jax.fold): the folded nets
compute what the unfolded ones do and what PyTorch does with the same weights
(tolerance as tests/test_pretrained.py), their variables are exactly what a
folded net declares, and the policy loaded from a checkpoint runs folded."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import torch

from selfcam_jax.checkpoint import VARIABLES, load_variables, model_from_description, read_description
from selfcam_jax.fold import fold_model, fold_variables
from selfcam_jax.learned import LearnedPolicy
from selfcam_jax.nets import SaliencyAugmentedNet, build_frame_to_action, build_saliency
from selfcam_jax.policy import SHIPPED_MODEL_DIR
from selfcam_jax.pretrained import import_state_dict
from tests.test_pretrained import TOLERANCE, max_difference, saliency_step_twins, state_of, template, torch_twin

SIZE = 32
TINY = 1 / 16


def random_variables(net, in_channels: int, seed: int) -> dict:
    """Variables of ``net`` drawn without compiling its initialiser: He-scaled
    kernels, BatchNorm statistics and affine terms far from 0/1 (fresh ones
    are the identity, which folding would leave unchanged)."""
    rng = np.random.default_rng(seed)
    low = {"mean": -0.5, "bias": -0.2, "var": 0.5, "scale": 0.5}

    def draw(tree: dict) -> dict:
        if "mean" in tree or "scale" in tree:  # a BatchNorm's statistics or its affine terms
            return {key: (rng.random(v.shape) * 0.5 + low[key]).astype(np.float32) for key, v in tree.items()}
        if "kernel" in tree:
            fan_in = int(np.prod(tree["kernel"].shape[:-1]))
            return {key: (rng.normal(size=v.shape) * np.sqrt(2 / fan_in)).astype(np.float32) for key, v in tree.items()}
        return {key: draw(v) for key, v in tree.items()}

    x = jax.ShapeDtypeStruct((1, SIZE, SIZE, in_channels), np.float32)
    return draw(dict(jax.eval_shape(lambda k, x: net.init(k, x), jax.random.key(0), x)))


def tiny_model(arch: str, saliency: str | None) -> tuple[SaliencyAugmentedNet, dict]:
    in_channels = 3 if saliency is None else 4
    net = build_frame_to_action(arch, in_channels, width=TINY)
    variables = {"network": random_variables(net, in_channels, 1)}
    saliency_net = None
    if saliency is not None:
        saliency_net = build_saliency(saliency, TINY)
        variables["saliency"] = random_variables(saliency_net, 3, 2)
    return SaliencyAugmentedNet(net, saliency_net), variables


def assert_trained_outputs(outputs: dict, expected: dict) -> None:
    """An inference net's head outputs are the trained net's, to the tolerance
    of tests/test_pretrained.py scaled by the largest output."""
    scale = max(float(np.abs(value).max()) for value in expected.values())
    assert max_difference(outputs, jax.tree.map(np.asarray, expected)) < TOLERANCE * max(1.0, scale)


def frames(count: int = 2, size: int = SIZE) -> np.ndarray:
    return np.random.default_rng(3).integers(0, 256, (count, size, size, 3)).astype(np.float32)


# PFA on ResNet-18 and MobileNetV2 are compared with PyTorch below.
@pytest.mark.parametrize("arch, saliency", [("resnet50", None), ("resnet18", "vgg16")])
def test_the_folded_model_computes_what_the_unfolded_one_does(arch, saliency):
    model, variables = tiny_model(arch, saliency)
    folded, folded_variables = fold_model(model, variables)
    expected, expected_produced = jax.jit(model.apply)(variables, frames())
    outputs, produced = jax.jit(folded.apply)(folded_variables, frames())
    assert produced.tolist() == expected_produced.tolist()
    assert_trained_outputs(outputs, expected)


@pytest.mark.parametrize("arch, saliency", [("resnet50", "resnet50"), ("mobilenet_v2", None), ("resnet18", "vgg16")])
def test_folded_variables_are_exactly_what_the_folded_net_declares(arch, saliency):
    model, variables = tiny_model(arch, saliency)
    folded, folded_variables = fold_model(model, variables)
    for name, net in (("network", folded.network), ("saliency", folded.saliency)):
        if net is None:
            continue
        channels = 3 if name == "saliency" else model.in_channels
        x = jax.ShapeDtypeStruct((1, SIZE, SIZE, channels), np.float32)
        declared = jax.eval_shape(lambda k, x, net=net: net.init(k, x), jax.random.key(0), x)
        assert "batch_stats" not in declared
        shapes = jax.tree.map(lambda leaf: (leaf.shape, leaf.dtype), folded_variables[name])
        assert shapes == jax.tree.map(lambda leaf: (leaf.shape, leaf.dtype), dict(declared))


def test_a_folded_net_refuses_to_train():
    model, variables = tiny_model("resnet18", None)
    folded, folded_variables = fold_model(model, variables)
    x = jax.ShapeDtypeStruct((1, SIZE, SIZE, 3), np.float32)
    with pytest.raises(ValueError, match="inference only"):
        jax.eval_shape(lambda v, x: folded.network.apply(v, x, train=True), folded_variables["network"], x)


def test_a_batchnorm_without_its_conv_is_named():
    variables = {"params": {"block": {"bn2": {"scale": np.ones(4), "bias": np.zeros(4)}}}}
    variables["batch_stats"] = {"block": {"bn2": {"mean": np.zeros(4), "var": np.ones(4)}}}
    with pytest.raises(ValueError, match="block/bn2: a BatchNorm without the conv 'conv2'"):
        fold_variables(variables)


def test_the_folded_saliency_step_matches_pytorch():
    """Folded PFA-ResNet-18 + ResNet-18 against the unfolded PyTorch twin of the same weights."""
    model, variables, twin = saliency_step_twins()
    folded, folded_variables = fold_model(model, variables)
    batch = frames(size=64)
    outputs, produced = jax.jit(folded.apply)(folded_variables, batch)
    twin = twin.eval()
    with torch.no_grad():
        expected, expected_produced = twin(torch.from_numpy(batch.transpose(0, 3, 1, 2).copy()))
    assert produced.tolist() == expected_produced.tolist()
    assert max_difference(outputs, {k: v.numpy() for k, v in expected.items()}) < TOLERANCE


def test_mobilenet_folded_matches_pytorch():
    twin = torch_twin("mobilenet_v2", 3, width=0.25)
    net = build_frame_to_action("mobilenet_v2", 3, width=0.25)
    variables = {"network": import_state_dict(net, template(net, 3), state_of(twin))[0]}
    folded, folded_variables = fold_model(SaliencyAugmentedNet(net), variables)
    x = np.random.default_rng(0).normal(size=(2, 64, 64, 3)).astype(np.float32)
    outputs = jax.jit(folded.network.apply)(folded_variables["network"], x)
    with torch.no_grad():
        expected = twin(torch.from_numpy(x.transpose(0, 3, 1, 2).copy()))
    assert max_difference(outputs, {k: v.numpy() for k, v in expected.items()}) < TOLERANCE


@pytest.mark.skipif(not (SHIPPED_MODEL_DIR / "model.json").is_file(), reason="no model shipped")
def test_the_policy_runs_the_shipped_model_folded_with_its_trained_outputs():
    policy = LearnedPolicy.from_checkpoint(SHIPPED_MODEL_DIR)
    assert policy.model.network.folded and "batch_stats" not in policy.variables["network"]
    description = read_description(SHIPPED_MODEL_DIR)
    model = model_from_description(description)
    variables = load_variables(SHIPPED_MODEL_DIR / VARIABLES)
    size = int(description["image_size"])
    batch = frames(size=size)
    expected, _ = jax.jit(model.apply)(variables, batch)
    outputs, _, _ = policy.predict_batch(batch)
    assert max_difference(outputs, jax.tree.map(np.asarray, expected)) < TOLERANCE
