"""Winograd's F(2×2, 3×3) (selfcam_jax.nets.winograd): it computes XLA's
3×3 stride-1 convolution on every size and padding the nets use, from a
kernel transformed once; the inference nets take it for exactly those
convolutions and leave the rest to the products; and a parameter that fits
neither form is refused by name."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfcam_jax.fold import fold_model
from selfcam_jax.nets.layers import conv_init, make_conv
from selfcam_jax.nets.matmul_conv import FLAX_2D
from selfcam_jax.nets.winograd import (
    WinogradConv,
    takes_winograd,
    winograd_conv,
    winograd_kernel,
    winograd_params,
)
from tests.test_fold import tiny_model

# Lavin & Gray's kernel transform, restated here so that a change to the module's fails the tests
G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]])


def _convolution(x: np.ndarray, kernel: np.ndarray, padding) -> np.ndarray:
    return np.asarray(jax.lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=FLAX_2D))


# (height, width, padding): even and odd maps (a partial last block), the
# nets' torch padding, none, and uneven padding
CASES = [
    (8, 8, ((1, 1), (1, 1))),
    (7, 5, ((1, 1), (1, 1))),
    (9, 6, ((0, 0), (0, 0))),
    (6, 7, ((2, 0), (1, 2))),
    (3, 3, ((1, 1), (1, 1))),
]


@pytest.mark.parametrize("height, width, padding", CASES)
def test_f2x2_3x3_computes_the_convolution(height, width, padding):
    rng = np.random.default_rng(height * 10 + width)
    x = rng.normal(size=(2, height, width, 5)).astype(np.float32)
    kernel = rng.normal(size=(3, 3, 5, 6)).astype(np.float32)
    expected = _convolution(x, kernel, padding)
    got = np.asarray(jax.jit(winograd_conv, static_argnums=2)(x, winograd_kernel(kernel), padding))
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_the_kernel_transform_is_g_g_gt_in_float64():
    kernel = np.zeros((3, 3, 1, 1), np.float32)
    kernel[:, :, 0, 0] = [[1, 2, 3], [4, 5, 6], [7, 8, 9]]
    transformed = winograd_kernel(kernel)[:, :, 0, 0]
    np.testing.assert_array_equal(transformed, (G @ kernel[:, :, 0, 0] @ G.T).astype(np.float32))
    assert transformed.dtype == np.float32
    with pytest.raises(ValueError, match=r"3×3, got shape \(1, 1, 1, 1\)"):
        winograd_kernel(np.zeros((1, 1, 1, 1)))


@pytest.mark.parametrize(
    "kernel, strides, dilation, groups, takes",
    [
        ((3, 3), 1, 1, 1, True),
        ((3, 3), (1, 1), (1, 1), 1, True),
        ((3, 3), 2, 1, 1, False),  # strided
        ((3, 3), 1, 3, 1, False),  # atrous
        ((3, 3), 1, 1, 4, False),  # grouped
        ((1, 1), 1, 1, 1, False),
        ((1, 9), 1, 1, 1, False),
    ],
)
def test_only_3x3_stride_1_convolutions_take_winograd(kernel, strides, dilation, groups, takes):
    assert takes_winograd(kernel, strides, dilation, groups) is takes


def test_the_inference_conv_picks_winograd_or_the_product_and_both_compute_the_convolution():
    conv = make_conv(jnp.float32, folded=True, matmul_convs=True)
    x = np.random.default_rng(3).normal(size=(1, 10, 10, 4)).astype(np.float32)
    kernel = np.random.default_rng(4).normal(size=(3, 3, 4, 8)).astype(np.float32)
    bias = np.zeros(8, np.float32)
    padding = ((1, 1), (1, 1))
    for strides, winograd in ((1, True), (2, False)):
        module = conv(8, (3, 3), strides, padding=padding)
        assert isinstance(module, WinogradConv) is winograd
        initialised = module.init(jax.random.key(0), jnp.asarray(x))["params"]
        assert set(initialised) == {"kernel", "bias"}
        held = winograd_kernel(kernel) if winograd else kernel
        assert initialised["kernel"].shape == held.shape
        got = np.asarray(module.apply({"params": {"kernel": held, "bias": bias}}, jnp.asarray(x)))
        expected = jax.lax.conv_general_dilated(x, kernel, (strides,) * 2, padding, dimension_numbers=FLAX_2D)
        np.testing.assert_allclose(got, np.asarray(expected), rtol=1e-5, atol=1e-5)


def test_a_fresh_winograd_conv_holds_the_transform_of_a_3x3_kernel_drawn_by_its_initialiser():
    x = jnp.zeros((1, 6, 6, 8), jnp.float32)
    held = WinogradConv(40, ((1, 1), (1, 1)), kernel_init=conv_init).init(jax.random.key(7), x)["params"]["kernel"]
    recovered = np.einsum("ia,abco,jb->ijco", np.linalg.pinv(G), np.asarray(held, np.float64), np.linalg.pinv(G))
    np.testing.assert_allclose(winograd_kernel(recovered), held, rtol=1e-5, atol=1e-6)  # in the transform's image
    # He-normal over fan-out (3·3·40 = 360), as nn.Conv's kernels in these nets
    assert 0.8 < recovered.std() / np.sqrt(2 / 360) < 1.2


def test_folding_for_a_cpu_transforms_exactly_the_winograd_kernels():
    model, variables = tiny_model("resnet18", "resnet18")
    _, lowered = fold_model(model, variables, matmul_convs=True)
    network = lowered["network"]["params"]["backbone"]
    assert network["layer1_0"]["conv1"]["kernel"].shape[:2] == (4, 4)  # 3×3, stride 1
    assert network["layer2_0"]["conv1"]["kernel"].shape[:2] == (3, 3)  # 3×3, stride 2
    assert network["conv1"]["kernel"].shape[:2] == (7, 7)  # the stem
    decoder = lowered["saliency"]["params"]["decoder"]
    assert decoder["c1"]["conv"]["kernel"].shape[:2] == (4, 4)
    assert decoder["c3_cpfe"]["atrous3"]["kernel"].shape[:2] == (3, 3)  # atrous: the product's


def test_a_parameter_in_neither_form_is_refused_by_its_path():
    shapes = {"block": {"conv": {"kernel": jax.ShapeDtypeStruct((4, 4, 2, 2), jnp.float32)}}}
    with pytest.raises(ValueError, match=r"/block/conv/kernel: a parameter of shape \(1, 1, 2, 2\) .* \(4, 4, 2, 2\)"):
        winograd_params({"block": {"conv": {"kernel": np.zeros((1, 1, 2, 2))}}}, shapes)
