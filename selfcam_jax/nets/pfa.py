"""Pyramid Feature Attention saliency network (Zhao & Wu, CVPR 2019), after
the authors' Keras code (Zhao & Wu, CVPR 2019), on a VGG16 or ResNet backbone with a width
multiplier. Output: saliency logits at input resolution, shape (N, H, W, 1);
``jax.nn.sigmoid`` gives the map in [0, 1].

Low level (C1, C2): Conv3×3 + BN + ReLU each, C2 up to C1's size, concat,
Conv3×3 + BN + ReLU, times the spatial attention computed from the high level.
High level (C3, C4, C5): a CPFE each, C4 and C5 up to C3's size, concat,
channel attention, Conv1×1 + BN + ReLU, up to C1's size.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from selfcam_jax.nets.layers import (
    ConvNormAct,
    Dtype,
    ModuleDef,
    make_conv,
    make_norm,
    resize_to,
    scaled_channels,
    torch_padding,
)
from selfcam_jax.nets.resnet import RESNETS, ResNetBackbone

CPFE_RATES = (3, 5, 7)
ATTENTION_KERNEL = 9


class VGG16Backbone(nn.Module):
    """Keras/torchvision VGG16 convolutions (3×3 + bias + ReLU, no BN), 2×2
    max-pools between blocks. Taps block1_conv2 (stride 1), block2_conv2 (2),
    block3_conv3 (4), block4_conv3 (8), block5_conv3 (16)."""

    width: float = 1.0
    dtype: Dtype = jnp.float32
    blocks: Sequence[tuple[int, int]] = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        del train  # no BatchNorm in VGG16
        x = jnp.asarray(x, self.dtype)
        taps = []
        for block, (channels, convs) in enumerate(self.blocks, start=1):
            if block > 1:
                x = nn.max_pool(x, (2, 2), strides=(2, 2))
            for index in range(1, convs + 1):
                x = nn.Conv(
                    scaled_channels(channels, self.width),
                    (3, 3),
                    padding=torch_padding(3),
                    dtype=self.dtype,
                    name=f"block{block}_conv{index}",
                )(x)
                x = nn.relu(x)
            taps.append(x)
        return taps


class CPFE(nn.Module):
    """Context-aware pyramid feature extraction: a 1×1 conv and three dilated
    3×3 convs side by side, concatenated, BN + ReLU."""

    filters: int
    conv: ModuleDef
    norm: ModuleDef

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        branches = [self.conv(self.filters, (1, 1), name="conv1x1")(x)]
        for rate in CPFE_RATES:
            branches.append(
                self.conv(
                    self.filters, (3, 3), padding=torch_padding(3, rate), kernel_dilation=rate, name=f"atrous{rate}"
                )(x)
            )
        return nn.relu(self.norm(name="bn")(jnp.concatenate(branches, axis=-1)))


class ChannelAttention(nn.Module):
    """Squeeze-and-excite: GAP -> Dense(C/4) ReLU -> Dense(C) sigmoid, × input."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        weights = jnp.mean(x, axis=(1, 2))
        weights = nn.relu(nn.Dense(max(1, channels // 4), dtype=self.dtype, name="squeeze")(weights))
        weights = nn.sigmoid(nn.Dense(channels, dtype=self.dtype, name="excite")(weights))
        return x * weights[:, None, None, :]


class SpatialAttention(nn.Module):
    """Two separable large-kernel branches (1×k then k×1, and k×1 then 1×k),
    each conv followed by BN (ReLU between), summed, sigmoid: one weight per
    pixel, shape (N, H, W, 1)."""

    conv: ModuleDef
    norm: ModuleDef

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, hidden = ATTENTION_KERNEL, max(1, x.shape[-1] // 2)
        row, column = (1, k), (k, 1)
        first = ConvNormAct(hidden, row, self.conv, self.norm, name="branch1_a")(x)
        first = ConvNormAct(1, column, self.conv, self.norm, act=None, name="branch1_b")(first)
        second = ConvNormAct(hidden, column, self.conv, self.norm, name="branch2_a")(x)
        second = ConvNormAct(1, row, self.conv, self.norm, act=None, name="branch2_b")(second)
        return nn.sigmoid(first + second)


class PFA(nn.Module):
    """The saliency network. ``backbone`` is "vgg16" or a ResNet name
    ("resnet18" … "resnet152"); ``width`` scales every layer's channels;
    ``folded``: BatchNorm folded into the convs (inference only);
    ``matmul_convs``: convolutions as matrix products (inference on CPU)."""

    backbone: str = "resnet50"
    width: float = 1.0
    dtype: Dtype = jnp.float32
    folded: bool = False
    matmul_convs: bool = False

    def setup(self) -> None:
        if self.backbone == "vgg16":
            self.encoder = VGG16Backbone(self.width, self.dtype)
        elif self.backbone in RESNETS:
            stages, block = RESNETS[self.backbone]
            self.encoder = ResNetBackbone(stages, block, self.width, self.dtype, self.folded, self.matmul_convs)
        else:
            raise ValueError(
                f"unknown saliency backbone {self.backbone!r}; choose vgg16 or one of {', '.join(RESNETS)}"
            )
        self.decoder = PFADecoder(self.width, self.dtype, self.folded, self.matmul_convs)

    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        c1, c2, c3, c4, c5 = self.encoder(x, train)
        logits = self.decoder(c1, c2, c3, c4, c5, train)
        return resize_to(logits, x.shape[1], x.shape[2]).astype(jnp.float32)


class PFADecoder(nn.Module):
    """Fuses the five taps into one channel of logits at C1's resolution."""

    width: float = 1.0
    dtype: Dtype = jnp.float32
    folded: bool = False
    matmul_convs: bool = False

    @nn.compact
    def __call__(
        self, c1: jax.Array, c2: jax.Array, c3: jax.Array, c4: jax.Array, c5: jax.Array, train: bool = False
    ) -> jax.Array:
        conv = make_conv(self.dtype, self.folded, self.matmul_convs)
        norm = make_norm(train, self.dtype, self.folded)
        low, cpfe = scaled_channels(64, self.width), scaled_channels(32, self.width)

        high = [CPFE(cpfe, conv, norm, name=f"c{level}_cpfe")(tap) for level, tap in ((3, c3), (4, c4), (5, c5))]
        high = jnp.concatenate([resize_to(h, c3.shape[1], c3.shape[2]) for h in high], axis=-1)
        high = ChannelAttention(self.dtype, name="channel_attention")(high)
        high = ConvNormAct(low, 1, conv, norm, name="c345")(high)
        high = resize_to(high, c1.shape[1], c1.shape[2])

        c1 = ConvNormAct(low, 3, conv, norm, name="c1")(c1)
        c2 = ConvNormAct(low, 3, conv, norm, name="c2")(c2)
        low_level = jnp.concatenate([c1, resize_to(c2, c1.shape[1], c1.shape[2])], axis=-1)
        low_level = ConvNormAct(low, 3, conv, norm, name="c12")(low_level)
        low_level = low_level * SpatialAttention(conv, norm, name="spatial_attention")(high)

        fused = jnp.concatenate([low_level, high], axis=-1)
        return nn.Conv(1, (3, 3), padding=torch_padding(3), dtype=self.dtype, name="out")(fused)
