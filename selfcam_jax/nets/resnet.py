"""ResNet-18/34/50/101/152 in Flax Linen, laid out like torchvision's (v1.5:
the stride of a Bottleneck sits on its 3×3 conv) so its state dicts import
one-to-one (``selfcam_jax.pretrained``). ``ResNetBackbone`` returns the five
feature taps the saliency net needs; ``MultiHeadResNet`` puts the six action
heads on the pooled last tap (thesis 4.1.3)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from selfcam_jax.nets.heads import ActionHeads
from selfcam_jax.nets.layers import (
    Dtype,
    ModuleDef,
    make_conv,
    make_norm,
    pooled,
    scaled_channels,
    torch_padding,
)


class BasicBlock(nn.Module):
    """Two 3×3 convs with an identity (or 1×1 projection) shortcut."""

    filters: int
    conv: ModuleDef
    norm: ModuleDef
    strides: int = 1
    expansion: ClassVar[int] = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = self.conv(self.filters, (3, 3), self.strides, padding=torch_padding(3), name="conv1")(x)
        y = nn.relu(self.norm(name="bn1")(y))
        y = self.conv(self.filters, (3, 3), padding=torch_padding(3), name="conv2")(y)
        y = self.norm(name="bn2")(y)
        return nn.relu(y + shortcut(self, x, self.filters))


class Bottleneck(nn.Module):
    """1×1 reduce, 3×3 (strided), 1×1 expand ×4, with a shortcut."""

    filters: int
    conv: ModuleDef
    norm: ModuleDef
    strides: int = 1
    expansion: ClassVar[int] = 4

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = self.conv(self.filters, (1, 1), name="conv1")(x)
        y = nn.relu(self.norm(name="bn1")(y))
        y = self.conv(self.filters, (3, 3), self.strides, padding=torch_padding(3), name="conv2")(y)
        y = nn.relu(self.norm(name="bn2")(y))
        y = self.conv(self.filters * 4, (1, 1), name="conv3")(y)
        y = self.norm(name="bn3")(y)
        return nn.relu(y + shortcut(self, x, self.filters * 4))


def shortcut(block: BasicBlock | Bottleneck, x: jax.Array, out_channels: int) -> jax.Array:
    """Identity, or a strided 1×1 conv + BN where the shape changes
    (torchvision's ``downsample``). Called from inside the block's compact
    ``__call__``, so its layers belong to that block."""
    if block.strides == 1 and x.shape[-1] == out_channels:
        return x
    x = block.conv(out_channels, (1, 1), block.strides, name="downsample_conv")(x)
    return block.norm(name="downsample_bn")(x)


class ResNetBackbone(nn.Module):
    """Stem (7×7/2 conv, BN, ReLU, 3×3/2 max-pool) and four stages. Returns the
    taps [stem (stride 2), layer1 (4), layer2 (8), layer3 (16), layer4 (32)].
    ``folded``: BatchNorm folded into the convs (inference only);
    ``matmul_convs``: convolutions as matrix products (inference on CPU)."""

    stage_sizes: Sequence[int]
    block_cls: ModuleDef
    width: float = 1.0
    dtype: Dtype = jnp.float32
    folded: bool = False
    matmul_convs: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        conv = make_conv(self.dtype, self.folded, self.matmul_convs)
        norm = make_norm(train, self.dtype, self.folded)
        x = jnp.asarray(x, self.dtype)
        x = conv(scaled_channels(64, self.width), (7, 7), 2, padding=torch_padding(7), name="conv1")(x)
        x = nn.relu(norm(name="bn1")(x))
        taps = [x]
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for stage, blocks in enumerate(self.stage_sizes):
            filters = scaled_channels(64 * 2**stage, self.width)
            for index in range(blocks):
                strides = 2 if stage > 0 and index == 0 else 1
                x = self.block_cls(filters, conv, norm, strides, name=f"layer{stage + 1}_{index}")(x)
            taps.append(x)
        return taps


class MultiHeadResNet(nn.Module):
    """Frame-to-action ResNet: backbone, pooled last tap (``pool``: the
    global average, or "moments", the average and each channel's centroid), six heads."""

    stage_sizes: Sequence[int]
    block_cls: ModuleDef
    head_sizes: tuple[tuple[str, int], ...]
    in_channels: int = 4
    regression: bool = False
    width: float = 1.0
    dtype: Dtype = jnp.float32
    folded: bool = False
    pool: str = "average"
    matmul_convs: bool = False

    def setup(self) -> None:
        self.backbone = ResNetBackbone(
            self.stage_sizes, self.block_cls, self.width, self.dtype, self.folded, self.matmul_convs
        )
        self.heads = ActionHeads(self.head_sizes, self.regression)

    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        return self.heads(self.features(x, train))

    def features(self, x: jax.Array, train: bool = False) -> jax.Array:
        """The pooled feature the heads read (what a torchvision ``fc`` sees)."""
        check_channels(x, self.in_channels)
        return pooled(self.backbone(x, train)[-1], self.pool)


def check_channels(x: jax.Array, expected: int) -> None:
    if x.shape[-1] != expected:
        raise ValueError(f"network built for {expected} input channels got an input of shape {tuple(x.shape)} (NHWC)")


RESNETS: dict[str, tuple[tuple[int, ...], ModuleDef]] = {
    "resnet18": ((2, 2, 2, 2), BasicBlock),
    "resnet34": ((3, 4, 6, 3), BasicBlock),
    "resnet50": ((3, 4, 6, 3), Bottleneck),
    "resnet101": ((3, 4, 23, 3), Bottleneck),
    "resnet152": ((3, 8, 36, 3), Bottleneck),
}
