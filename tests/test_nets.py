"""Network structure: head shapes, parameter counts equal to
torchvision's, BatchNorm in training vs evaluation, the PFA saliency net, and
the saliency-augmented forward pass (1 % threshold, 4th channel, frozen)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfcam_jax.binning import BinSpec
from selfcam_jax.nets import (
    ARCHITECTURES,
    SaliencyAugmentedNet,
    actions_from_outputs,
    build_frame_to_action,
    build_saliency,
    init_variables,
    threshold_saliency,
)
from selfcam_jax.nets.layers import resize_to
from selfcam_jax.nets.pipeline import rgb_input, vegetation_maps

KEY = jax.random.key(0)
TINY = 1 / 16  # width multiplier that keeps every test net small


def param_count(tree) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(tree))


def abstract_variables(net, in_channels: int, size: int = 224):
    """Variable shapes without computing anything (no compilation)."""
    x = jax.ShapeDtypeStruct((1, size, size, in_channels), jnp.float32)
    return jax.eval_shape(lambda k, x: net.init(k, x), KEY, x)


# torchvision's parameter counts minus its 1000-class classifier (fc / classifier.1).
TORCHVISION_BACKBONE_PARAMS = {
    "resnet18": 11_689_512 - 513_000,
    "resnet34": 21_797_672 - 513_000,
    "resnet50": 25_557_032 - 2_049_000,
    "resnet101": 44_549_160 - 2_049_000,
    "resnet152": 60_192_808 - 2_049_000,
    "mobilenet_v2": 3_504_872 - 1_281_000,
}


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_parameter_counts_match_torchvision(arch):
    variables = abstract_variables(build_frame_to_action(arch, in_channels=3), 3)
    params = dict(variables["params"])
    heads = params.pop("heads")
    assert param_count(params) == TORCHVISION_BACKBONE_PARAMS[arch]
    feature = 512 if arch in ("resnet18", "resnet34") else 1280 if arch == "mobilenet_v2" else 2048
    assert param_count(heads) == (feature + 1) * (3 * 3 + 30 + 15 + 17)


# The heads are one module (nets.heads.ActionHeads) on every backbone; the
# deep ResNets' structure is covered by the parameter counts above.
@pytest.mark.parametrize("arch", ["resnet18", "resnet50", "mobilenet_v2"])
@pytest.mark.parametrize("head_kind", ["classification", "regression"])
def test_head_shapes(arch, head_kind):
    net = build_frame_to_action(arch, in_channels=4, head_kind=head_kind, width=TINY)
    variables = abstract_variables(net, 4, 64)
    outputs = jax.eval_shape(lambda v, x: net.apply(v, x), variables, jax.ShapeDtypeStruct((2, 64, 64, 4), jnp.float32))
    sizes = BinSpec().num_classes(head_kind)
    for name, size in sizes.items():
        expected = (2,) if head_kind == "regression" and name.endswith("_mag") else (2, size)
        assert outputs[name].shape == expected, name
        assert outputs[name].dtype == jnp.float32


def test_moments_pooling_tells_the_heads_where_each_feature_is():
    from selfcam_jax.nets.layers import moments_pool

    features = np.zeros((2, 4, 5, 2), np.float32)
    features[0, 0, 4, 0] = 3.0  # top right
    features[1, 3, 0, 0] = 1.0  # bottom left
    features[:, :, :, 1] = 1.0  # everywhere: centred
    pooled = np.asarray(moments_pool(jnp.asarray(features)))
    np.testing.assert_allclose(pooled[:, :2], features.mean(axis=(1, 2)), atol=1e-6)
    np.testing.assert_allclose(pooled[:, 2:4], [[1.0, 0.0], [-1.0, 0.0]], atol=1e-5)  # x, per channel
    np.testing.assert_allclose(pooled[:, 4:], [[-1.0, 0.0], [1.0, 0.0]], atol=1e-5)  # y, per channel
    assert np.all(np.asarray(moments_pool(jnp.zeros((1, 3, 3, 4))))[:, 4:] == 0)  # silent channels: no position


@pytest.mark.parametrize("arch", ["resnet18", "mobilenet_v2"])
def test_moments_pooled_heads_read_three_times_the_channels(arch):
    average = build_frame_to_action(arch, in_channels=3, width=TINY)
    moments = build_frame_to_action(arch, in_channels=3, width=TINY, pool="moments")
    width_of = lambda net: abstract_variables(net, 3, 64)["params"]["heads"]["pan_dir"]["kernel"].shape[0]  # noqa: E731
    assert width_of(moments) == 3 * width_of(average)


def test_four_channel_stem_and_channel_check():
    net = build_frame_to_action("resnet18", in_channels=4, width=TINY)
    stem = abstract_variables(net, 4)["params"]["backbone"]["conv1"]["kernel"]
    assert stem.shape[:3] == (7, 7, 4)
    with pytest.raises(ValueError, match="4 input channels"):
        jax.eval_shape(lambda: net.init(KEY, jnp.zeros((1, 32, 32, 3))))


@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(arch="resnet20"), "unknown architecture"),
        (dict(in_channels=2), "in_channels"),
        (dict(head_kind="ordinal"), "head_kind"),
        (dict(width=0), "width"),
        (dict(pool="max"), "pool"),
    ],
)
def test_factory_rejects_bad_configuration(bad, message):
    kwargs = dict(arch="resnet18", in_channels=4) | bad
    with pytest.raises(ValueError, match=message):
        build_frame_to_action(**kwargs)
    with pytest.raises(ValueError, match="saliency backbone"):
        build_saliency("alexnet")


def test_bfloat16_compute_keeps_float32_params_and_outputs():
    net = build_frame_to_action("resnet18", in_channels=4, width=TINY, dtype=jnp.bfloat16)
    variables = abstract_variables(net, 4, 32)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(variables["params"]))
    x = jax.ShapeDtypeStruct((1, 32, 32, 4), jnp.float32)
    assert jax.eval_shape(net.apply, variables, x)["zoom_mag"].dtype == jnp.float32


@pytest.mark.parametrize("backbone", ["vgg16", "resnet18", "resnet50"])
def test_saliency_net_outputs_one_logit_per_pixel(backbone):
    saliency = build_saliency(backbone, width=TINY)
    x = jax.ShapeDtypeStruct((2, 48, 64, 3), jnp.float32)
    variables = jax.eval_shape(lambda k, x: saliency.init(k, x), KEY, x)
    logits = jax.eval_shape(lambda v, x: saliency.apply(v, x), variables, x)
    assert logits.shape == (2, 48, 64, 1)


def test_saliency_width_multiplier_scales_parameters():
    def count(width):
        saliency = build_saliency("resnet18", width)
        x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
        return param_count(jax.eval_shape(lambda k, x: saliency.init(k, x), KEY, x)["params"])

    # Convolutions dominate and scale with width squared.
    assert 12 < count(1.0) / count(0.25) < 17


def test_threshold_zeroes_maps_below_one_percent():
    maps = jnp.zeros((3, 10, 10, 1))
    maps = maps.at[0].set(0.0099)  # total 0.99 < 1 % of 100
    maps = maps.at[1].set(0.0101)  # total 1.01: kept
    maps = maps.at[2, 0, 0, 0].set(1.0).at[2, 0, 1, 0].set(0.5)  # 1.5: kept
    kept, produced = threshold_saliency(maps)
    assert produced.tolist() == [False, True, True]
    assert float(jnp.abs(kept[0]).max()) == 0.0
    np.testing.assert_array_equal(kept[1:], maps[1:])


def test_the_vegetation_map_is_the_excess_green_index_thresholded():
    pixels = np.array(
        [
            [[40, 200, 50], [120, 140, 120], [128, 128, 128]],  # leaf green, pale tray green, grey
            [[5, 20, 5], [200, 80, 60], [40, 60, 200]],  # dark green, blue, red
        ],
        np.uint8,
    )
    maps, produced = vegetation_maps(jnp.asarray(pixels[None]))
    values = np.asarray(maps)[0, ..., 0]
    assert values[0, 0] > 0.99  # excess green 0.52
    assert values[0, 1] < 0.25 and values[0, 2] < 0.01  # 0.11, a soft edge below the threshold; 0
    assert values[1, 0] == 0.0  # too dark to judge
    assert values[1, 1] < 0.01 and values[1, 2] < 0.01  # less green than grey
    assert bool(produced[0])
    _, grey = vegetation_maps(jnp.full((1, 8, 8, 3), 128.0))
    assert not bool(grey[0])  # no green at all: no map, as a saliency net's empty map


def test_the_vegetation_map_is_plant_where_the_classical_policy_finds_green_enough():
    """The map is the classical policy's excess-green index computed in the
    graph (selfcam_jax.classical.excess_green, with its dark cut-off), halfway
    up its soft edge at the classical vegetation threshold: the two must not drift apart."""
    from selfcam_jax.classical import ClassicalConfig, excess_green

    frame = np.random.default_rng(3).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    frame[:8] //= 8  # some pixels too dark to judge colour
    exg = excess_green(frame)
    clear = np.abs(exg - ClassicalConfig().min_exg) > 1e-3  # away from the threshold itself
    maps, _ = vegetation_maps(jnp.asarray(frame[None]), fraction=0.0)
    plant = np.asarray(maps)[0, ..., 0] > 0.5
    np.testing.assert_array_equal(plant[clear], (exg > ClassicalConfig().min_exg)[clear])


def test_the_fourth_channel_is_a_saliency_map_or_the_vegetation_map_not_both():
    net = build_frame_to_action("resnet18", in_channels=4, width=TINY)
    model = SaliencyAugmentedNet(net, vegetation=True)
    assert model.in_channels == 4
    batch = frames()
    x, produced = jax.jit(model.inputs)({}, batch)
    np.testing.assert_array_equal(x[..., 3:], vegetation_maps(batch)[0])
    with pytest.raises(ValueError, match="not both"):
        SaliencyAugmentedNet(net, build_saliency("resnet18", width=TINY), vegetation=True)


@pytest.fixture(scope="module")
def augmented():
    """A tiny saliency + ResNet-18 pair, with its jitted functions compiled once."""
    saliency = build_saliency("resnet18", width=TINY)
    net = build_frame_to_action("resnet18", in_channels=4, width=TINY)
    variables = {"saliency": init_variables(saliency, KEY, 3, 32), "network": init_variables(net, KEY, 4, 32)}
    model = SaliencyAugmentedNet(net, saliency)
    return model, variables, jax.jit(model.inputs), jax.jit(model.apply)


def frames(count: int = 3, seed: int = 0) -> jax.Array:
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.integers(0, 256, (count, 32, 32, 3)), jnp.float32)


def test_batchnorm_training_versus_evaluation(augmented):
    model, variables, inputs, _ = augmented
    net, net_variables = model.network, variables["network"]
    x, _ = inputs(variables, frames())
    other = x.at[1:].set(3.0 * x[1:] + 1.0)  # same first frame, different batch-mates
    evaluate = jax.jit(lambda v, b: net.apply(v, b, train=False)["pan_dir"][0])
    train = jax.jit(lambda v, b: net.apply(v, b, train=True, mutable=["batch_stats"]))
    # Evaluation: running averages, so a frame's output ignores its batch-mates.
    np.testing.assert_allclose(evaluate(net_variables, x), evaluate(net_variables, other), rtol=1e-5, atol=1e-6)
    # Training: batch statistics, which move the running averages.
    (first, updates), (second, _) = train(net_variables, x), train(net_variables, other)
    assert not np.allclose(first["pan_dir"][0], second["pan_dir"][0])
    old = jax.tree.leaves(net_variables["batch_stats"])
    new = jax.tree.leaves(updates["batch_stats"])
    assert any(not np.allclose(a, b) for a, b in zip(old, new))


def test_saliency_map_is_the_fourth_channel(augmented):
    model, variables, inputs, _ = augmented
    batch = frames()
    x, produced = inputs(variables, batch)
    assert x.shape == (3, 32, 32, 4) and produced.shape == (3,)
    np.testing.assert_allclose(x[..., :3], rgb_input(batch), rtol=1e-6, atol=1e-6)
    caffe_input = batch - jnp.array([103.939, 116.779, 123.68])
    logits = jax.jit(model.saliency.apply)(variables["saliency"], caffe_input)
    expected, _ = threshold_saliency(jax.nn.sigmoid(logits))
    np.testing.assert_allclose(x[..., 3:], expected, rtol=1e-5, atol=1e-6)


def test_saliency_stays_frozen_in_evaluation_mode(augmented):
    model, variables, inputs, _ = augmented
    batch = frames()

    def saliency_channel_total(saliency_variables):
        x, _ = model.inputs({"saliency": saliency_variables}, batch)
        return x[..., 3].sum()

    grads = jax.jit(jax.grad(saliency_channel_total))(variables["saliency"])
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
    # Evaluation mode: a frame's map does not depend on its batch-mates.
    others = batch.at[1:].set(255.0 - batch[1:])
    np.testing.assert_allclose(inputs(variables, batch)[0][0], inputs(variables, others)[0][0], rtol=1e-5, atol=1e-6)


def test_forward_gives_actions(augmented):
    _, variables, _, apply = augmented
    outputs, produced = apply(variables, frames())
    actions = actions_from_outputs(outputs, saliency_found=produced)
    assert len(actions) == 3
    assert all(-1.0 <= a.dx <= 1.0 and -16 <= a.dz <= 16 for a in actions)
    assert [a.saliency_found for a in actions] == [bool(p) for p in produced]


def test_without_saliency_the_input_is_rgb():
    net = build_frame_to_action("mobilenet_v2", in_channels=3, width=TINY)
    model = SaliencyAugmentedNet(net)
    variables = {"network": abstract_variables(net, 3, 32)}
    x, produced = model.inputs(variables, frames(1))
    np.testing.assert_array_equal(x, rgb_input(frames(1)))
    assert bool(produced[0])
    outputs, _ = jax.eval_shape(model.apply, variables, frames(1))
    assert outputs["tilt_mag"].shape == (1, 15)


@pytest.mark.parametrize("shape, size", [((2, 7, 5, 3), (28, 10)), ((1, 6, 4, 1), (9, 10))])
def test_bilinear_upsampling_matches_jax_image_resize(shape, size):
    # Whole factors (×4, ×2) take the fused path; 9×10 from 6×4 falls back.
    x = np.random.default_rng(3).normal(size=shape).astype(np.float32)
    expected = jax.jit(lambda x: jax.image.resize(x, (shape[0], *size, shape[3]), "bilinear"))(x)
    np.testing.assert_allclose(jax.jit(lambda x: resize_to(x, *size))(x), expected, rtol=1e-5, atol=1e-6)
