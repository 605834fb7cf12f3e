"""Convolutions as matrix products, for inference on XLA:CPU.

At batch 1, XLA:CPU runs some convolutions on one core however many it has
(all of a ResNet's 3×3 convolutions on 56×56 maps, through YNNPACK or
Eigen alike), while a matrix product of the same size runs on all of them.
``conv_as_matmul`` is a drop-in for ``jax.lax.conv_general_dilated`` that
computes a convolution as one product instead:

- a 1×1 convolution is the product of the (strided) pixels with the kernel;
- a k×l one first gathers, for every output pixel, the k·l input pixels
  under the kernel side by side ("im2col"), then multiplies once;
- where gathering would cost too much, a k×l one of stride 1 multiplies
  the input once by every tap's kernel side by side, then adds the k·l
  products, each shifted by its tap ("shifted products").

All compute the same sums as the convolution, in another order, so outputs
agree to float32 rounding. Gathering costs memory: on 112×112 maps the
gathered pixels of a 3×3 convolution over 64 channels (29 MB) made it 5×
slower than XLA's own, while on 56×56 maps (7 MB) it was faster. So a
convolution whose gathered pixels would exceed ``MAX_COLUMNS`` values is
computed as shifted products when its input holds at most ``MAX_SHIFTED``
values, or its products do; else it stays XLA's, and so do grouped
convolutions, input dilation and layouts other than Flax's (NHWC, HWIO).
Measured in docs/networks.md, "Inference speed on CPU".

The inference nets compute their 3×3 stride-1 convolutions by Winograd's
F(2×2, 3×3) instead (``nets.winograd``, faster still); what reaches this
module there is the rest: 1×1 and strided convolutions, the ResNet stem,
the atrous ones and the spatial attention's 1×9 and 9×1.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

Padding = str | Sequence[tuple[int, int]]

# Flax's nn.Conv on an NHWC input passes these dimension numbers.
FLAX_2D = jax.lax.ConvDimensionNumbers(lhs_spec=(0, 3, 1, 2), rhs_spec=(3, 2, 0, 1), out_spec=(0, 3, 1, 2))

# 2**21 float32 values (8 MiB) of gathered pixels: a ResNet's 3×3 convolutions
# on 56×56×64 maps (1.8 M) and its 7×7 stem on a 224×224 frame (1.8 M) are
# lowered; the saliency decoder's 3×3 convolutions on 112×112×64 maps (7.2 M)
# are not. (Set when the 3×3 stride-1 ones came here; they are Winograd's now.)
MAX_COLUMNS = 2**21
# 2**20 float32 values (4 MiB): with shifted products the PFA-ResNet-50
# saliency net takes 0.92–0.97 of its time without (bench/shifted_products.py);
# its decoder's 3×3 over 112×112×128 (1.6 M in, 7.5 M of products) took
# 1.7–1.9× XLA's time as shifted products, and with freed memory kept
# (selfcam_jax.working_memory) the same time within 5 %, so it stays XLA's.
MAX_SHIFTED = 2**20


def _explicit_padding(
    padding: Padding, spatial: tuple[int, int], reach: tuple[int, int], strides: tuple[int, int]
) -> tuple[tuple[int, int], ...]:
    if isinstance(padding, str):
        return tuple(jax.lax.padtype_to_pads(spatial, reach, strides, padding))
    return tuple((int(low), int(high)) for low, high in padding)


def _columns(
    x: jax.Array, kernel: tuple[int, int], strides: tuple[int, int], dilation: tuple[int, int], out: tuple[int, int]
) -> jax.Array:
    """(N, Ho, Wo, kh·kw·C): each output pixel's input pixels under the kernel,
    kernel row by kernel row, in the order of an HWIO kernel's reshape."""
    (kh, kw), (sh, sw), (dh, dw), (out_h, out_w) = kernel, strides, dilation, out
    taps = [
        x[:, i * dh : i * dh + sh * (out_h - 1) + 1 : sh, j * dw : j * dw + sw * (out_w - 1) + 1 : sw, :]
        for i in range(kh)
        for j in range(kw)
    ]
    return taps[0] if len(taps) == 1 else jnp.concatenate(taps, axis=-1)


def _is_plain(
    lhs: jax.Array,
    rhs: jax.Array,
    lhs_dilation: Sequence[int] | None,
    dimension_numbers: Any,
    feature_group_count: int,
    **kwargs: Any,
) -> bool:
    """One group, no input dilation, Flax's 2-D layout: what a product computes."""
    return (
        lhs.ndim == 4
        and all(d == 1 for d in lhs_dilation or ())
        and feature_group_count == 1
        and kwargs.get("batch_group_count", 1) == 1
        and jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers) == FLAX_2D
    )


def conv_as_matmul(
    lhs: jax.Array,
    rhs: jax.Array,
    window_strides: Sequence[int],
    padding: Padding,
    lhs_dilation: Sequence[int] | None = None,
    rhs_dilation: Sequence[int] | None = None,
    dimension_numbers: Any = None,
    feature_group_count: int = 1,
    precision: Any = None,
    **kwargs: Any,
) -> jax.Array:
    """``jax.lax.conv_general_dilated``, computed as one matrix product where
    that pays on XLA:CPU (module docstring), by XLA's convolution elsewhere."""

    def xla_conv() -> jax.Array:
        return jax.lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
            feature_group_count, precision=precision, **kwargs,
        )  # fmt: skip

    if not _is_plain(lhs, rhs, lhs_dilation, dimension_numbers, feature_group_count, **kwargs):
        return xla_conv()
    strides = (int(window_strides[0]), int(window_strides[1]))
    dilation = (1, 1) if rhs_dilation is None else (int(rhs_dilation[0]), int(rhs_dilation[1]))
    kernel = (int(rhs.shape[0]), int(rhs.shape[1]))
    reach = ((kernel[0] - 1) * dilation[0] + 1, (kernel[1] - 1) * dilation[1] + 1)
    pads = _explicit_padding(padding, (lhs.shape[1], lhs.shape[2]), reach, strides)
    out = tuple(
        (size + low + high - extent) // stride + 1
        for size, (low, high), extent, stride in zip(lhs.shape[1:3], pads, reach, strides, strict=True)
    )
    gathered = lhs.shape[0] * out[0] * out[1] * kernel[0] * kernel[1] * rhs.shape[2]
    padded = (lhs.shape[1] + sum(pads[0])) * (lhs.shape[2] + sum(pads[1]))
    products = lhs.shape[0] * padded * kernel[0] * kernel[1] * rhs.shape[3]
    shifted = strides == (1, 1) and min(lhs.size, products) <= MAX_SHIFTED
    if gathered > MAX_COLUMNS and not shifted:
        return xla_conv()
    if any(p != (0, 0) for p in pads):
        lhs = jnp.pad(lhs, ((0, 0), pads[0], pads[1], (0, 0)))
    if gathered > MAX_COLUMNS:
        return _shifted_products(lhs, rhs, dilation, (out[0], out[1]), precision, **kwargs)
    columns = _columns(lhs, kernel, strides, dilation, (out[0], out[1]))
    return jnp.einsum("nhwc,cd->nhwd", columns, rhs.reshape(-1, rhs.shape[-1]), precision=precision, **kwargs)


def _shifted_products(
    x: jax.Array, rhs: jax.Array, dilation: tuple[int, int], out: tuple[int, int], precision: Any, **kwargs: Any
) -> jax.Array:
    """A stride-1 convolution of the padded input ``x``: one product with every
    tap's kernel side by side (N, H, W, kh·kw·O), then the taps' slices of it
    added, each shifted by its tap, in one fused pass."""
    kh, kw, channels, features = rhs.shape
    taps = rhs.transpose(2, 0, 1, 3).reshape(channels, kh * kw * features)
    products = jnp.einsum("nhwc,cd->nhwd", x, taps, precision=precision, **kwargs)
    (dh, dw), (out_h, out_w) = dilation, out
    total = None
    for i in range(kh):
        for j in range(kw):
            tap = (i * kw + j) * features
            part = products[:, i * dh : i * dh + out_h, j * dw : j * dw + out_w, tap : tap + features]
            total = part if total is None else total + part
    assert total is not None  # a kernel has at least one tap
    return total
