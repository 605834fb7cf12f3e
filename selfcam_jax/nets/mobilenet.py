"""MobileNetV2 (Sandler et al. 2018) in Flax Linen, laid out like torchvision's
``mobilenet_v2`` (same channel rounding, same layer order) so its state dicts
import one-to-one; six action heads replace the classifier (thesis 4.1.4)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selfcam_jax.nets.heads import ActionHeads
from selfcam_jax.nets.layers import ConvNormAct, Dtype, ModuleDef, make_conv, make_depthwise_conv, make_norm, pooled
from selfcam_jax.nets.resnet import check_channels

# (expansion t, output channels c, repeats n, first stride s), the paper's Table 2.
INVERTED_RESIDUAL_SETTING = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


def make_divisible(value: float, divisor: int = 8) -> int:
    """torchvision's channel rounding: nearest multiple of ``divisor``, never
    more than 10 % below ``value``."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return rounded + divisor if rounded < 0.9 * value else rounded


def relu6(x: jax.Array) -> jax.Array:
    return jnp.clip(x, 0.0, 6.0)


class InvertedResidual(nn.Module):
    """1×1 expand (skipped when t = 1), 3×3 depthwise, 1×1 linear projection;
    a residual connection when stride 1 keeps the channel count."""

    out_channels: int
    strides: int
    expand_ratio: int
    conv: ModuleDef
    depthwise_conv: ModuleDef
    norm: ModuleDef

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        in_channels = x.shape[-1]
        hidden = int(round(in_channels * self.expand_ratio))
        y = x
        if self.expand_ratio != 1:
            y = ConvNormAct(hidden, 1, self.conv, self.norm, relu6, name="expand")(y)
        y = ConvNormAct(
            hidden, 3, self.depthwise_conv, self.norm, relu6, strides=self.strides, groups=hidden, name="depthwise"
        )(y)
        y = self.conv(self.out_channels, (1, 1), name="project_conv")(y)
        y = self.norm(name="project_bn")(y)
        return x + y if self.strides == 1 and in_channels == self.out_channels else y


class MobileNetV2(nn.Module):
    """MobileNetV2 with a width multiplier, dropout before the heads as
    torchvision's classifier (pass ``rngs={"dropout": key}`` when training)."""

    head_sizes: tuple[tuple[str, int], ...]
    in_channels: int = 4
    regression: bool = False
    width: float = 1.0
    dropout_rate: float = 0.2
    dtype: Dtype = jnp.float32
    folded: bool = False  # BatchNorm folded into the convs (inference only)
    pool: str = "average"  # or "moments" (selfcam_jax.nets.layers.moments_pool)
    matmul_convs: bool = False  # convolutions as matrix products (inference on CPU)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        check_channels(x, self.in_channels)
        conv = make_conv(self.dtype, self.folded, self.matmul_convs)
        norm = make_norm(train, self.dtype, self.folded)
        depthwise = make_depthwise_conv(self.dtype, self.folded)
        x = jnp.asarray(x, self.dtype)
        x = ConvNormAct(make_divisible(32 * self.width), 3, conv, norm, relu6, strides=2, name="features_0")(x)
        index = 1
        for expand_ratio, channels, repeats, first_stride in INVERTED_RESIDUAL_SETTING:
            for repeat in range(repeats):
                x = InvertedResidual(
                    make_divisible(channels * self.width),
                    first_stride if repeat == 0 else 1,
                    expand_ratio,
                    conv,
                    depthwise,
                    norm,
                    name=f"features_{index}",
                )(x)
                index += 1
        last_channels = make_divisible(1280 * max(1.0, self.width))
        x = ConvNormAct(last_channels, 1, conv, norm, relu6, name=f"features_{index}")(x)
        x = pooled(x, self.pool)
        x = nn.Dropout(self.dropout_rate, deterministic=not train)(x)
        return ActionHeads(self.head_sizes, self.regression, name="heads")(x)
