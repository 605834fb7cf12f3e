"""Building blocks shared by the networks: convolutions padded the PyTorch way
(so imported torchvision weights give the same numbers), BatchNorm with the
PyTorch running-average convention, channel scaling for width multipliers,
and the folded variant (``folded=True``) for inference, in which every
convolution carries its BatchNorm's affine map as kernel scale and bias
(``selfcam_jax.fold``)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from selfcam_jax.nets.matmul_conv import conv_as_matmul
from selfcam_jax.nets.winograd import WinogradConv, takes_winograd

ModuleDef = Any
Dtype = Any

# torchvision initialises convolutions with He-normal over fan-out.
conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def scaled_channels(channels: int, width: float) -> int:
    """Channels of a layer under a width multiplier (at least one)."""
    return max(1, int(round(channels * width)))


def torch_padding(kernel: int | tuple[int, int], dilation: int = 1) -> tuple[tuple[int, int], ...]:
    """Symmetric padding of PyTorch's ``padding=(k-1)//2*dilation``. XLA's "SAME"
    pads stride-2 layers asymmetrically (more at the end), which would shift
    every feature by half a pixel against imported weights."""
    kernel = (kernel, kernel) if isinstance(kernel, int) else kernel
    return tuple(((k - 1) // 2 * dilation,) * 2 for k in kernel)


def make_conv(dtype: Dtype, folded: bool = False, matmul_convs: bool = False) -> ModuleDef:
    """A convolution in the compute dtype: bias-free where a BatchNorm follows
    it, with a bias where that BatchNorm has been folded into it;
    ``matmul_convs``: computed as matrix products where that is faster on
    XLA:CPU: a 3×3 stride-1 one by Winograd's F(2×2, 3×3)
    (``selfcam_jax.nets.winograd``, its kernel held transformed), any other
    as one product (``selfcam_jax.nets.matmul_conv``, the same variables)."""
    lowering = conv_as_matmul if matmul_convs else jax.lax.conv_general_dilated
    conv = functools.partial(
        nn.Conv, use_bias=folded, dtype=dtype, kernel_init=conv_init, conv_general_dilated=lowering
    )
    if not matmul_convs:
        return conv
    winograd = functools.partial(WinogradConv, use_bias=folded, dtype=dtype, kernel_init=conv_init)
    return functools.partial(_inference_conv, conv, winograd)


def _inference_conv(
    conv: ModuleDef,
    winograd: ModuleDef,
    features: int,
    kernel_size: tuple[int, int],
    strides: int | tuple[int, int] = 1,
    *,
    padding: Any = "SAME",
    kernel_dilation: int | tuple[int, int] = 1,
    feature_group_count: int = 1,
    name: str | None = None,
) -> nn.Module:
    """``nn.Conv``'s arguments -> a ``WinogradConv`` where F(2×2, 3×3) computes
    the convolution (with explicit padding, as the nets give it), else the
    product-lowered ``nn.Conv``."""
    if takes_winograd(kernel_size, strides, kernel_dilation, feature_group_count) and not isinstance(padding, str):
        return winograd(features, padding=padding, name=name)
    return conv(
        features, kernel_size, strides, padding=padding, kernel_dilation=kernel_dilation,
        feature_group_count=feature_group_count, name=name,
    )  # fmt: skip


# PyTorch's BatchNorm2d default, which the imported weights were trained with.
BATCH_NORM_EPSILON = 1e-5


def make_norm(train: bool, dtype: Dtype, folded: bool = False) -> ModuleDef:
    """BatchNorm: batch statistics while training, running averages otherwise.
    PyTorch's momentum 0.1 is Flax's 0.9 (weight of the old average). In a
    folded net the conv before it has taken it over (``FoldedNorm``)."""
    if folded:
        if train:
            raise ValueError("a net with BatchNorm folded into its convolutions is for inference only (train=False)")
        return FoldedNorm
    return functools.partial(
        nn.BatchNorm, use_running_average=not train, momentum=0.9, epsilon=BATCH_NORM_EPSILON, dtype=dtype
    )


class FoldedNorm(nn.Module):
    """Where a BatchNorm stood before folding: nothing left to do, and no
    variables (its scale and shift are now the conv's kernel and bias)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return x


class DepthwiseConv(nn.Module):
    """A drop-in for ``nn.Conv`` with ``feature_group_count`` = channels (one
    filter per channel): k² shifted multiply-adds that XLA fuses into one
    loop. XLA:CPU runs grouped convolutions 10–20× slower than that. The
    parameter is the same ``kernel`` of shape (kh, kw, 1, C), and a ``bias``
    (C,) in the folded net."""

    features: int
    kernel_size: tuple[int, int]
    strides: int = 1
    padding: tuple[tuple[int, int], tuple[int, int]] = ((1, 1), (1, 1))
    kernel_dilation: int = 1
    feature_group_count: int = 1
    use_bias: bool = False
    dtype: Dtype = jnp.float32
    kernel_init: Callable = conv_init

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels, (kh, kw), s = x.shape[-1], self.kernel_size, self.strides
        if not self.features == self.feature_group_count == channels or self.kernel_dilation != 1:
            raise ValueError("DepthwiseConv is only a depthwise, undilated convolution")
        kernel = self.param("kernel", self.kernel_init, (kh, kw, 1, channels), jnp.float32)
        x, kernel = jnp.asarray(x, self.dtype), jnp.asarray(kernel, self.dtype)
        padded = jnp.pad(x, ((0, 0), *self.padding, (0, 0)))
        out_h = (padded.shape[1] - kh) // s + 1
        out_w = (padded.shape[2] - kw) // s + 1
        out = jnp.zeros((x.shape[0], out_h, out_w, channels), self.dtype)
        for i in range(kh):
            for j in range(kw):
                window = jax.lax.slice(
                    padded,
                    (0, i, j, 0),
                    (x.shape[0], i + s * (out_h - 1) + 1, j + s * (out_w - 1) + 1, channels),
                    (1, s, s, 1),
                )
                out = out + window * kernel[i, j, 0]
        if self.use_bias:
            out = out + jnp.asarray(self.param("bias", nn.initializers.zeros, (channels,), jnp.float32), self.dtype)
        return out


def make_depthwise_conv(dtype: Dtype, folded: bool = False) -> ModuleDef:
    return functools.partial(DepthwiseConv, use_bias=folded, dtype=dtype)


class ConvNormAct(nn.Module):
    """Conv -> BatchNorm -> activation, named ``conv`` and ``bn``."""

    features: int
    kernel: int | tuple[int, int]
    conv: ModuleDef
    norm: ModuleDef
    act: Callable[[jax.Array], jax.Array] | None = nn.relu
    strides: int = 1
    dilation: int = 1
    groups: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = (self.kernel, self.kernel) if isinstance(self.kernel, int) else self.kernel
        x = self.conv(
            self.features,
            kernel,
            strides=self.strides,
            padding=torch_padding(kernel, self.dilation),
            kernel_dilation=self.dilation,
            feature_group_count=self.groups,
            name="conv",
        )(x)
        x = self.norm(name="bn")(x)
        return x if self.act is None else self.act(x)


def resize_to(x: jax.Array, height: int, width: int) -> jax.Array:
    """Bilinear resize of an NHWC map (half-pixel centres, edges clamped: as
    PyTorch's ``interpolate(..., align_corners=False)`` when upsampling).
    Whole-number upsampling factors take ``upsample_axis``: plain elementwise
    loops, 1.5–2.3× faster on CPU than ``jax.image.resize``'s matrix products."""
    if x.shape[1:3] == (height, width):
        return x
    if height % x.shape[1] == 0 and width % x.shape[2] == 0:
        x = upsample_axis(x, height // x.shape[1], axis=1)
        return upsample_axis(x, width // x.shape[2], axis=2)
    return jax.image.resize(x, (x.shape[0], height, width, x.shape[3]), "bilinear")


def upsample_axis(x: jax.Array, factor: int, axis: int) -> jax.Array:
    """Bilinear ×``factor`` along ``axis``: output ``factor·i + r`` samples the
    input at ``i + δ_r``, δ_r = (r + ½)/factor − ½, between the neighbours
    (clamped at the edges)."""
    if factor == 1:
        return x
    n = x.shape[axis]
    take = functools.partial(jax.lax.slice_in_dim, x, axis=axis)
    previous = jnp.concatenate([take(0, 1), take(0, n - 1)], axis=axis)
    following = jnp.concatenate([take(1, n), take(n - 1, n)], axis=axis)
    phases = []
    for r in range(factor):
        delta = (r + 0.5) / factor - 0.5
        neighbour = following if delta >= 0 else previous
        phases.append(x + abs(delta) * (neighbour - x))
    stacked = jnp.stack(phases, axis=axis + 1)
    return stacked.reshape(x.shape[:axis] + (n * factor,) + x.shape[axis + 1 :])


def global_average_pool(x: jax.Array) -> jax.Array:
    return jnp.mean(x, axis=(1, 2))


def moments_pool(x: jax.Array) -> jax.Array:
    """Each channel's mean and, beside it, where in the frame it is: the
    centroid of its (non-negative) activations in x and y, from −1 (left, top)
    to 1 (right, bottom). An average alone keeps "what" but lets the heads
    read "where" only through padding effects at the border, and the offset
    heads are about nothing but where; the centroid gives them a position
    finer than the feature map's own grid. N×H×W×C -> N×3C."""
    height, width = x.shape[1:3]
    weights = x.astype(jnp.float32)
    total = jnp.sum(weights, axis=(1, 2)) + 1e-6
    across = jnp.linspace(-1.0, 1.0, width) if width > 1 else jnp.zeros(1)
    down = jnp.linspace(-1.0, 1.0, height) if height > 1 else jnp.zeros(1)
    centre_x = jnp.einsum("nhwc,w->nc", weights, across) / total
    centre_y = jnp.einsum("nhwc,h->nc", weights, down) / total
    return jnp.concatenate([total / (height * width), centre_x, centre_y], axis=-1).astype(x.dtype)


POOLINGS: dict[str, Callable[[jax.Array], jax.Array]] = {"average": global_average_pool, "moments": moments_pool}
POOLS = tuple(POOLINGS)


def pooled(x: jax.Array, pool: str) -> jax.Array:
    """The feature the heads read: ``pool`` is one of POOLS."""
    if pool not in POOLINGS:
        raise ValueError(f"pool must be one of {', '.join(POOLS)}, got {pool!r}")
    return POOLINGS[pool](x)
