"""Building blocks shared by the networks: convolutions padded the PyTorch way
(so imported torchvision weights give the same numbers), BatchNorm with the
PyTorch running-average convention, and channel scaling for width multipliers."""

from __future__ import annotations

import functools
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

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


def make_conv(dtype: Dtype) -> ModuleDef:
    """A bias-free convolution (a BatchNorm follows it) in the compute dtype."""
    return functools.partial(nn.Conv, use_bias=False, dtype=dtype, kernel_init=conv_init)


def make_norm(train: bool, dtype: Dtype) -> ModuleDef:
    """BatchNorm: batch statistics while training, running averages otherwise.
    PyTorch's momentum 0.1 is Flax's 0.9 (weight of the old average)."""
    return functools.partial(nn.BatchNorm, use_running_average=not train, momentum=0.9,
                             epsilon=1e-5, dtype=dtype)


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
        x = self.conv(self.features, kernel, strides=self.strides,
                      padding=torch_padding(kernel, self.dilation),
                      kernel_dilation=self.dilation, feature_group_count=self.groups,
                      name="conv")(x)
        x = self.norm(name="bn")(x)
        return x if self.act is None else self.act(x)


def resize_to(x: jax.Array, height: int, width: int) -> jax.Array:
    """Bilinear resize of an NHWC map (half-pixel centres, as PyTorch's
    ``interpolate(..., align_corners=False)`` when upsampling)."""
    if x.shape[1:3] == (height, width):
        return x
    return jax.image.resize(x, (x.shape[0], height, width, x.shape[3]), "bilinear")


def global_average_pool(x: jax.Array) -> jax.Array:
    return jnp.mean(x, axis=(1, 2))
