"""Saliency-augmented frame-to-action forward pass (thesis 4.2).

The frozen saliency net runs in evaluation mode on Caffe-mean-centred BGR
pixels; its map is zeroed when its total intensity is below 1 % of the most it
could be (H·W), and is concatenated to the ImageNet-normalised RGB frame as a
fourth channel for the frame-to-action net. In place of a saliency net, the
fourth channel can be the frame's vegetation map: its excess-green index,
the plant cue of the classical policy, which needs no training and reads the
same on every species.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

# The authors' PFA code feeds Keras VGG16 "caffe" inputs: BGR minus these means.
CAFFE_BGR_MEAN = (103.939, 116.779, 123.68)
# torchvision's ImageNet statistics (RGB, on pixels scaled to [0, 1]), which
# every imported ResNet / MobileNetV2 checkpoint was trained with.
IMAGENET_RGB_MEAN = (0.485, 0.456, 0.406)
IMAGENET_RGB_STD = (0.229, 0.224, 0.225)
SALIENCY_THRESHOLD = 0.01
# The vegetation map: pixels greener than the classical policy's vegetation
# threshold (excess green 0.15: pale trays and walls sit near 0.1) read as
# plant, with a soft edge so that faint leaves read as partly plant; pixels
# too dark to judge colour (R + G + B < 40) read as none.
VEGETATION_EXG = 0.15
VEGETATION_SOFTNESS = 0.03
VEGETATION_DARK = 40.0

Variables = Any  # a Flax variable dict {"params": ..., "batch_stats": ...}


def saliency_input(frames_bgr: jax.Array) -> jax.Array:
    """BGR pixels 0..255 -> the saliency net's input."""
    return jnp.asarray(frames_bgr, jnp.float32) - jnp.asarray(CAFFE_BGR_MEAN, jnp.float32)


def rgb_input(frames_bgr: jax.Array) -> jax.Array:
    """BGR pixels 0..255 -> ImageNet-normalised RGB."""
    rgb = jnp.asarray(frames_bgr, jnp.float32)[..., ::-1] / 255.0
    return (rgb - jnp.asarray(IMAGENET_RGB_MEAN)) / jnp.asarray(IMAGENET_RGB_STD)


def threshold_saliency(maps: jax.Array, fraction: float = SALIENCY_THRESHOLD) -> tuple[jax.Array, jax.Array]:
    """Zero each map (N, H, W, 1) in [0, 1] whose total intensity is below
    ``fraction`` of H·W (thesis 4.2.1). Returns the maps and, per frame,
    whether it "produced a saliency map"."""
    capacity = maps.shape[1] * maps.shape[2]
    produced = jnp.sum(maps, axis=(1, 2, 3)) >= fraction * capacity
    return jnp.where(produced[:, None, None, None], maps, 0.0), produced


def saliency_maps(
    saliency: nn.Module, variables: Variables, frames_bgr: jax.Array, fraction: float = SALIENCY_THRESHOLD
) -> tuple[jax.Array, jax.Array]:
    """Thresholded saliency maps of BGR frames. Always evaluation mode (running
    BN statistics) and no gradient: the saliency net stays frozen while the
    frame-to-action net trains."""
    logits = saliency.apply(variables, saliency_input(frames_bgr), train=False)
    return threshold_saliency(jax.lax.stop_gradient(jax.nn.sigmoid(logits)), fraction)


def vegetation_maps(frames_bgr: jax.Array, fraction: float = SALIENCY_THRESHOLD) -> tuple[jax.Array, jax.Array]:
    """Thresholded vegetation maps (N, H, W, 1) of BGR frames 0..255: the
    excess-green index (2G − R − B) / (R + G + B), soft-thresholded."""
    blue, green, red = jnp.moveaxis(jnp.asarray(frames_bgr, jnp.float32), -1, 0)
    total = blue + green + red
    exg = (2 * green - red - blue) / (total + 1e-6)
    maps = jax.nn.sigmoid((exg - VEGETATION_EXG) / VEGETATION_SOFTNESS) * (total >= VEGETATION_DARK)
    return threshold_saliency(maps[..., None], fraction)


@dataclass(frozen=True)
class SaliencyAugmentedNet:
    """A frame-to-action net, optionally fed a saliency channel: the map of a
    saliency net, or with ``vegetation`` the frame's vegetation map.

    ``variables`` for ``inputs``/``apply`` is ``{"saliency": ..., "network": ...}``
    ("saliency" absent when ``saliency`` is None). Training code calls
    ``inputs`` and then ``network.apply(variables["network"], x, train=True,
    mutable=["batch_stats"])``; inference calls ``apply``.
    """

    network: nn.Module
    saliency: nn.Module | None = None
    threshold: float = SALIENCY_THRESHOLD
    vegetation: bool = False

    def __post_init__(self):
        if self.vegetation and self.saliency is not None:
            raise ValueError("the fourth channel is a saliency net's map or the vegetation map, not both")

    @property
    def in_channels(self) -> int:
        return 4 if self.saliency is not None or self.vegetation else 3

    def inputs(self, variables: dict[str, Variables], frames_bgr: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Network input (N, H, W, 3 or 4) and per-frame "saliency produced"
        (all True without a saliency net)."""
        rgb = rgb_input(frames_bgr)
        if self.vegetation:
            maps, produced = vegetation_maps(frames_bgr, self.threshold)
        elif self.saliency is not None:
            maps, produced = saliency_maps(self.saliency, variables["saliency"], frames_bgr, self.threshold)
        else:
            return rgb, jnp.ones(rgb.shape[0], bool)
        return jnp.concatenate([rgb, maps], axis=-1), produced

    def apply(self, variables: dict[str, Variables], frames_bgr: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
        """Six head outputs and "saliency produced", evaluation mode."""
        x, produced = self.inputs(variables, frames_bgr)
        return self.network.apply(variables["network"], x, train=False), produced
