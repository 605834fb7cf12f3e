"""The networks (thesis 4.1–4.2): the PFA saliency net, the multi-head ResNet-18…152
and MobileNetV2 frame-to-action nets, and the saliency-augmented forward pass.

Training and evaluation code builds them only through the factories here::

    net = build_frame_to_action("resnet101", in_channels=4)
    saliency = build_saliency("resnet50")
    model = SaliencyAugmentedNet(net, saliency)
    variables = {"saliency": init_variables(saliency, key, 3),
                 "network": init_variables(net, key, 4)}
    outputs, produced = model.apply(variables, frames_bgr)   # (N, 224, 224, 3) BGR
    dx, dy, dz = decode_outputs(outputs)
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selfcam_jax.binning import BinSpec, actions_from_outputs, decode_outputs
from selfcam_jax.nets.heads import head_sizes
from selfcam_jax.nets.layers import POOLS, Dtype
from selfcam_jax.nets.mobilenet import MobileNetV2
from selfcam_jax.nets.pfa import PFA
from selfcam_jax.nets.pipeline import SaliencyAugmentedNet, saliency_maps, threshold_saliency
from selfcam_jax.nets.resnet import RESNETS, MultiHeadResNet
from selfcam_jax.working_memory import keep_freed_memory

ARCHITECTURES = (*RESNETS, "mobilenet_v2")
SALIENCY_BACKBONES = ("vgg16", *RESNETS)
SALIENCY_SOURCES = ("net", "vegetation")  # the fourth channel: a PFA net's map, or the vegetation map
HEAD_KINDS = ("classification", "regression")
INPUT_SIZE = 224  # thesis 4.1


def build_frame_to_action(
    arch: str,
    in_channels: int = 4,
    head_kind: str = "classification",
    width: float = 1.0,
    bins: BinSpec = BinSpec(),
    dtype: Dtype = jnp.float32,
    pool: str = "average",
) -> nn.Module:
    """A frame-to-action net: ``arch`` in ARCHITECTURES, 3 (RGB) or 4 (RGB +
    saliency) input channels, classification or regression magnitude heads,
    channels scaled by ``width``, computing in ``dtype`` (parameters float32),
    the last feature map pooled by ``pool`` (one of POOLS)."""
    if in_channels not in (3, 4):
        raise ValueError(f"in_channels must be 3 (RGB) or 4 (RGB + saliency), got {in_channels}")
    if head_kind not in HEAD_KINDS:
        raise ValueError(f"head_kind must be one of {HEAD_KINDS}, got {head_kind!r}")
    if width <= 0:
        raise ValueError(f"width must be positive, got {width}")
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
    sizes = head_sizes(head_kind, bins)
    regression = head_kind == "regression"
    if arch == "mobilenet_v2":
        return MobileNetV2(sizes, in_channels, regression, width, dtype=dtype, pool=pool)
    if arch in RESNETS:
        stages, block = RESNETS[arch]
        return MultiHeadResNet(stages, block, sizes, in_channels, regression, width, dtype, pool=pool)
    raise ValueError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHITECTURES)}")


def build_saliency(backbone: str = "resnet50", width: float = 1.0, dtype: Dtype = jnp.float32) -> PFA:
    """The PFA saliency net on ``backbone`` ("vgg16" or a ResNet name)."""
    if backbone not in SALIENCY_BACKBONES:
        raise ValueError(f"unknown saliency backbone {backbone!r}; choose one of {', '.join(SALIENCY_BACKBONES)}")
    if width <= 0:
        raise ValueError(f"width must be positive, got {width}")
    return PFA(backbone, width, dtype)


# XLA:CPU runs every convolution through YNNPACK when asked (its defaults leave
# some to XLA): ResNet-50 inference needs 25 % less CPU time on a 2-core Xeon
# and 15–20 % less on a 2-core AMD EPYC (docs/networks.md, "Inference speed on
# CPU"). The option is per compilation, so it changes nothing else in the
# process; other backends ignore it.
CPU_INFERENCE_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"}


def inference_compiler_options() -> dict[str, str]:
    """``compiler_options`` for ``jax.jit`` of an inference forward pass."""
    return dict(CPU_INFERENCE_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}


def inference_matmul_convs() -> bool:
    """Whether inference nets compute their convolutions as matrix products
    (``matmul_conv``): on XLA:CPU, where at batch 1 a ResNet's convolutions
    on large maps run on one core and a product runs on all (ResNet-50 25 %
    faster on a 2-core AMD EPYC, docs/networks.md); not on accelerators,
    whose own convolutions are what they are built for."""
    return jax.default_backend() == "cpu"


def keep_inference_memory() -> bool:
    """On XLA:CPU, keep the memory a forward pass frees for the next one
    (``selfcam_jax.working_memory``); an accelerator's working memory is not
    the host's, so elsewhere nothing changes. Returns whether it is kept."""
    return jax.default_backend() == "cpu" and keep_freed_memory()


# The initialiser runs once, so it is compiled without LLVM's optimisations:
# its random-number code otherwise takes ~8× longer to compile (20 s for a
# ResNet-18 on 2 cores) than it will ever take to run.
ONE_OFF_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def init_variables(model: nn.Module, key: jax.Array, in_channels: int, image_size: int = INPUT_SIZE) -> dict:
    """Fresh variables ({"params", "batch_stats"}) for ``model``."""
    dummy = jnp.zeros((1, image_size, image_size, in_channels), jnp.float32)
    init = jax.jit(lambda k: model.init(k, dummy, train=False))
    return init.lower(key).compile(ONE_OFF_COMPILER_OPTIONS)(key)


__all__ = [
    "ARCHITECTURES",
    "SALIENCY_BACKBONES",
    "SALIENCY_SOURCES",
    "HEAD_KINDS",
    "POOLS",
    "INPUT_SIZE",
    "BinSpec",
    "MobileNetV2",
    "MultiHeadResNet",
    "PFA",
    "SaliencyAugmentedNet",
    "actions_from_outputs",
    "build_frame_to_action",
    "build_saliency",
    "decode_outputs",
    "inference_compiler_options",
    "inference_matmul_convs",
    "keep_inference_memory",
    "init_variables",
    "saliency_maps",
    "threshold_saliency",
]
