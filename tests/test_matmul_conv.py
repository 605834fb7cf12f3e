"""Convolutions as matrix products (selfcam_jax.nets.matmul_conv): every
kind of convolution the nets hold computes what XLA's convolution computes,
gathered or, past the gathering limit, as shifted products;
what a product cannot compute, or would gather too much for, is left to XLA;
and the inference nets built with it compute the trained nets' outputs,
compiled with the inference options on this CPU and with XLA's own code
held to SSE4.2 (no AVX, AVX2 or FMA)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from selfcam_jax import machine, nets
from selfcam_jax.fold import fold_model
from selfcam_jax.nets import inference_compiler_options, inference_matmul_convs, matmul_conv
from selfcam_jax.nets.matmul_conv import FLAX_2D, conv_as_matmul
from tests.test_fold import assert_trained_outputs, frames, tiny_model

# (kernel, strides, rhs dilation, padding) as the nets use them, and odd sizes
CONVOLUTIONS = [
    ((1, 1), (1, 1), (1, 1), "SAME"),  # a bottleneck's 1×1
    ((1, 1), (2, 2), (1, 1), "SAME"),  # a downsampling 1×1 on an odd map
    ((3, 3), (1, 1), (1, 1), ((1, 1), (1, 1))),  # torch_padding(3)
    ((3, 3), (2, 2), (1, 1), ((1, 1), (1, 1))),  # a strided 3×3
    ((3, 3), (2, 2), (1, 1), "SAME"),  # XLA's asymmetric padding
    ((7, 7), (2, 2), (1, 1), ((3, 3), (3, 3))),  # the ResNet stem
    ((3, 3), (1, 1), (3, 3), ((3, 3), (3, 3))),  # a CPFE atrous branch
    ((1, 9), (1, 1), (1, 1), ((0, 0), (4, 4))),  # spatial attention's rows
    ((9, 1), (1, 1), (1, 1), ((4, 4), (0, 0))),  # and columns
    ((3, 2), (1, 2), (1, 1), "VALID"),
]


def _operands(kernel: tuple[int, int], channels: int = 5, features: int = 6, size: tuple[int, int] = (11, 9)):
    rng = np.random.default_rng(0)
    lhs = rng.normal(size=(2, *size, channels)).astype(np.float32)
    rhs = rng.normal(size=(*kernel, channels, features)).astype(np.float32)
    return lhs, rhs


def _primitives(function, *operands) -> set[str]:
    return {equation.primitive.name for equation in jax.make_jaxpr(function)(*operands).jaxpr.eqns}


def _assert_a_product_computes_the_convolution(kernel, strides, dilation, padding) -> None:
    lhs, rhs = _operands(kernel)

    def as_product(lhs, rhs):
        return conv_as_matmul(lhs, rhs, strides, padding, rhs_dilation=dilation, dimension_numbers=FLAX_2D)

    expected = jax.lax.conv_general_dilated(
        lhs, rhs, strides, padding, rhs_dilation=dilation, dimension_numbers=FLAX_2D
    )
    assert "conv_general_dilated" not in _primitives(as_product, lhs, rhs)
    np.testing.assert_allclose(np.asarray(as_product(lhs, rhs)), np.asarray(expected), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("kernel, strides, dilation, padding", CONVOLUTIONS)
def test_a_product_computes_the_convolution(kernel, strides, dilation, padding):
    _assert_a_product_computes_the_convolution(kernel, strides, dilation, padding)


@pytest.mark.parametrize("kernel, strides, dilation, padding", [c for c in CONVOLUTIONS if c[1] == (1, 1)])
def test_past_the_gathering_limit_shifted_products_compute_the_convolution(
    monkeypatch, kernel, strides, dilation, padding
):
    monkeypatch.setattr(matmul_conv, "MAX_COLUMNS", 0)  # these small inputs are under MAX_SHIFTED
    _assert_a_product_computes_the_convolution(kernel, strides, dilation, padding)


def test_grouped_and_input_dilated_convolutions_stay_xla_convolutions():
    lhs, rhs = _operands((3, 3), channels=6)
    _, grouped = _operands((3, 3), channels=3)  # two groups of three channels

    def in_groups(lhs, rhs):
        return conv_as_matmul(lhs, rhs, (1, 1), "SAME", dimension_numbers=FLAX_2D, feature_group_count=2)

    def dilated_input(lhs, rhs):
        padding = ((1, 1), (1, 1))
        return conv_as_matmul(lhs, rhs, (1, 1), padding, lhs_dilation=(2, 2), dimension_numbers=FLAX_2D)

    assert "conv_general_dilated" in _primitives(in_groups, lhs, grouped)
    assert "conv_general_dilated" in _primitives(dilated_input, lhs, rhs)


def test_a_convolution_that_would_gather_too_much_stays_an_xla_convolution(monkeypatch):
    lhs, rhs = _operands((3, 3))
    gathered = 2 * 11 * 9 * 3 * 3 * 5  # batch × output pixels × kernel taps × channels
    monkeypatch.setattr(matmul_conv, "MAX_SHIFTED", 0)  # nor as shifted products

    def traced(limit: int) -> set[str]:
        monkeypatch.setattr(matmul_conv, "MAX_COLUMNS", limit)
        # a new function each time: JAX caches a function's trace
        return _primitives(lambda x, w: conv_as_matmul(x, w, (1, 1), "SAME", dimension_numbers=FLAX_2D), lhs, rhs)

    assert "conv_general_dilated" not in traced(gathered)
    assert "conv_general_dilated" in traced(gathered - 1)


def test_shifted_products_need_stride_1_and_a_small_input_or_small_products(monkeypatch):
    lhs, rhs = _operands((3, 3))  # input 2·11·9·5 = 990 values; products 2·13·11·9·6 = 15444
    monkeypatch.setattr(matmul_conv, "MAX_COLUMNS", 0)

    def routes(limit: int, strides: tuple[int, int] = (1, 1)) -> set[str]:
        monkeypatch.setattr(matmul_conv, "MAX_SHIFTED", limit)
        padding = ((1, 1), (1, 1))
        return _primitives(lambda x, w: conv_as_matmul(x, w, strides, padding, dimension_numbers=FLAX_2D), lhs, rhs)

    assert "conv_general_dilated" not in routes(990)
    assert "conv_general_dilated" in routes(989)
    assert "conv_general_dilated" in routes(10**6, strides=(2, 2))


def test_on_cpu_inference_nets_compute_convolutions_as_products(monkeypatch):
    assert jax.default_backend() == "cpu"
    assert inference_matmul_convs()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert not inference_matmul_convs()


# ResNet-50's bottlenecks, MobileNetV2 (its depthwise convolutions stay XLA's),
# and the saliency step (PFA on ResNet-18: CPFE's atrous and spatial attention's
# 1×9 convolutions).
@pytest.mark.parametrize("arch, saliency", [("resnet50", None), ("mobilenet_v2", None), ("resnet18", "resnet18")])
@pytest.mark.parametrize("isa", [None, "SSE4_2"])
def test_inference_nets_with_products_compute_the_trained_outputs(arch, saliency, isa):
    model, variables = tiny_model(arch, saliency)
    lowered_model, lowered_variables = fold_model(model, variables, matmul_convs=True)
    assert lowered_model.network.matmul_convs and lowered_model.network.folded
    expected, expected_produced = jax.jit(model.apply)(variables, frames())
    options = {**inference_compiler_options(), **({} if isa is None else {"xla_cpu_max_isa": isa})}
    compiled = jax.jit(lowered_model.apply).lower(lowered_variables, frames()).compile(options)
    outputs, produced = compiled(lowered_variables, frames())
    assert produced.tolist() == expected_produced.tolist()
    assert_trained_outputs(outputs, expected)


def test_the_nets_hold_no_matmul_convs_unless_asked():
    model, variables = tiny_model("resnet18", "resnet18")
    folded, _ = fold_model(model, variables)
    assert not folded.network.matmul_convs and not folded.saliency.matmul_convs
    assert nets.build_frame_to_action("resnet18", 3).matmul_convs is False


def test_the_per_convolution_bench_times_every_route_on_the_same_sums():
    pytest.importorskip("torch")
    from bench import conv_shapes

    shape = conv_shapes.Shape("tiny 3×3", 12, 8, 8, 3, 1, 2)
    row = conv_shapes.measure(shape, frames=2)
    assert row["max_rel_diff"] < 1e-5
    for route in ("xla", "product", "torch"):
        assert row[route]["ms"] > 0 and row[route]["cores"] > 0
    # the row keeps the ratio to 3 decimals: a relative tolerance fails when PyTorch is slowed by other work
    assert row["product_ratio"] == round(row["product"]["ms"] / row["torch"]["ms"], 3)
    table = conv_shapes.format_table([row], machine.describe(with_torch=True))
    assert table.splitlines()[2].split()[:3] == ["tiny", "3×3", "2"]
    assert table.splitlines()[-1].startswith("machine: ")


@pytest.mark.parametrize("kernel, dilation", [((1, 9), 1), (3, 2)])
def test_the_per_convolution_bench_times_the_saliency_decoders_kinds_too(kernel, dilation):
    pytest.importorskip("torch")
    from bench import conv_shapes

    shape = conv_shapes.Shape("tiny", 12, 4, 6, kernel, 1, 1, dilation=dilation)
    assert conv_shapes.measure(shape, frames=2)["max_rel_diff"] < 1e-5
    assert {s.name for s in conv_shapes.NETS["pfa-decoder"][1]} >= {"c1 3×3 64", "c12 3×3 128→64"}


def test_the_shifted_products_bench_compares_two_routes_to_the_same_outputs(monkeypatch, capsys):
    from bench import shifted_products

    monkeypatch.setattr(matmul_conv, "MAX_COLUMNS", 0)  # so that the small net's convolutions take them
    assert shifted_products.main(["--backbone", "resnet18", "--width", "0.25", "--size", "64", "--calls", "2"]) == 0
    out = capsys.readouterr().out
    difference = float(out.split("outputs differ by ")[1].split()[0])
    assert 0 < difference < 1e-5  # two routes (not the same code twice), the same sums
    assert "ratio " in out and out.rstrip().splitlines()[-1].startswith("machine: ")
    assert shifted_products.main(["--calls", "0"]) == 2
