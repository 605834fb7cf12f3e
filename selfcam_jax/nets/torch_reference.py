"""PyTorch twins of the Flax networks, with torchvision's module names (so
``state_dict()`` keys are torchvision's), for the numerical-parity tests and
the JAX-vs-PyTorch inference benchmark. torchvision itself is not used: it does
not install beside the CPU torch wheel here.

Needs torch (the ``bench`` extra); importing this module without it fails with
an ImportError that says so.
"""

from __future__ import annotations

try:
    import torch
    import torch.nn.functional as F
    from torch import nn
except ImportError as error:  # pragma: no cover - depends on the environment
    raise ImportError("the PyTorch reference models need torch: pip install -e '.[bench]'") from error

from selfcam_jax.binning import HEAD_NAMES, MAGNITUDE_HEADS
from selfcam_jax.nets.layers import scaled_channels
from selfcam_jax.nets.mobilenet import INVERTED_RESIDUAL_SETTING, make_divisible
from selfcam_jax.nets.pfa import ATTENTION_KERNEL, CPFE_RATES
from selfcam_jax.nets.pipeline import CAFFE_BGR_MEAN, IMAGENET_RGB_MEAN, IMAGENET_RGB_STD, SALIENCY_THRESHOLD

RESNET_LAYOUT = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
    "resnet101": ("bottleneck", (3, 4, 23, 3)),
    "resnet152": ("bottleneck", (3, 8, 36, 3)),
}


def conv_bn(
    in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, groups: int = 1
) -> tuple[nn.Conv2d, nn.BatchNorm2d]:
    conv = nn.Conv2d(in_ch, out_ch, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False)
    return conv, nn.BatchNorm2d(out_ch)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, filters: int, stride: int):
        super().__init__()
        self.conv1, self.bn1 = conv_bn(in_ch, filters, 3, stride)
        self.conv2, self.bn2 = conv_bn(filters, filters)
        self.downsample = downsample(in_ch, filters, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_ch: int, filters: int, stride: int):
        super().__init__()
        self.conv1, self.bn1 = conv_bn(in_ch, filters, 1)
        self.conv2, self.bn2 = conv_bn(filters, filters, 3, stride)
        self.conv3, self.bn3 = conv_bn(filters, filters * 4, 1)
        self.downsample = downsample(in_ch, filters * 4, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


def downsample(in_ch: int, out_ch: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(*conv_bn(in_ch, out_ch, 1, stride))


def action_heads(features: int, sizes: dict[str, int]) -> nn.ModuleDict:
    return nn.ModuleDict({name: nn.Linear(features, sizes[name]) for name in HEAD_NAMES})


def run_heads(heads: nn.ModuleDict, features: torch.Tensor, regression: bool) -> dict[str, torch.Tensor]:
    outputs = {}
    for name, head in heads.items():
        out = head(features)
        outputs[name] = out[:, 0] if regression and name in MAGNITUDE_HEADS else out
    return outputs


class ResNet(nn.Module):
    """torchvision ResNet; with ``head_sizes`` six heads replace ``fc``, and
    with ``head_sizes=None`` ``forward`` returns the five feature taps."""

    def __init__(
        self,
        arch: str,
        in_channels: int = 3,
        head_sizes: dict[str, int] | None = None,
        regression: bool = False,
        width: float = 1.0,
    ):
        super().__init__()
        kind, stages = RESNET_LAYOUT[arch]
        block = BasicBlock if kind == "basic" else Bottleneck
        channels = scaled_channels(64, width)
        self.conv1 = nn.Conv2d(in_channels, channels, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        for stage, blocks in enumerate(stages):
            filters = scaled_channels(64 * 2**stage, width)
            layer = []
            for index in range(blocks):
                layer.append(block(channels, filters, 2 if stage > 0 and index == 0 else 1))
                channels = filters * block.expansion
            setattr(self, f"layer{stage + 1}", nn.Sequential(*layer))
        self.regression = regression
        self.heads = None if head_sizes is None else action_heads(channels, head_sizes)

    def taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = F.relu(self.bn1(self.conv1(x)))
        taps = [x]
        x = F.max_pool2d(x, 3, 2, 1)
        for stage in range(1, 5):  # layer1..4, set by name in __init__ (torchvision's keys)
            x = getattr(self, f"layer{stage}")(x)
            taps.append(x)
        return taps

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.taps(x)[-1].mean(dim=(2, 3))

    def forward(self, x: torch.Tensor):
        if self.heads is None:
            return self.taps(x)
        return run_heads(self.heads, self.features(x), self.regression)


class ConvBNReLU6(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, groups: int = 1):
        super().__init__(*conv_bn(in_ch, out_ch, kernel, stride, groups), nn.ReLU6())


class InvertedResidual(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int, expand_ratio: int):
        super().__init__()
        hidden = int(round(in_ch * expand_ratio))
        self.use_residual = stride == 1 and in_ch == out_ch
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(ConvBNReLU6(in_ch, hidden, 1))
        layers += [
            ConvBNReLU6(hidden, hidden, 3, stride, hidden),
            nn.Conv2d(hidden, out_ch, 1, bias=False),
            nn.BatchNorm2d(out_ch),
        ]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x) if self.use_residual else self.conv(x)


class MobileNetV2(nn.Module):
    """torchvision MobileNetV2 (``features`` 0..18); six heads replace the
    classifier. Evaluation only (no dropout)."""

    def __init__(self, in_channels: int, head_sizes: dict[str, int], regression: bool = False, width: float = 1.0):
        super().__init__()
        channels = make_divisible(32 * width)
        layers: list[nn.Module] = [ConvBNReLU6(in_channels, channels, 3, 2)]
        for expand_ratio, c, repeats, first_stride in INVERTED_RESIDUAL_SETTING:
            out = make_divisible(c * width)
            for repeat in range(repeats):
                layers.append(InvertedResidual(channels, out, first_stride if repeat == 0 else 1, expand_ratio))
                channels = out
        last = make_divisible(1280 * max(1.0, width))
        layers.append(ConvBNReLU6(channels, last, 1))
        self.features = nn.Sequential(*layers)
        self.regression = regression
        self.heads = action_heads(last, head_sizes)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return run_heads(self.heads, self.features(x).mean(dim=(2, 3)), self.regression)


class ConvBNReLU(nn.Module):
    """Mirrors the Flax ``ConvNormAct``: attributes ``conv`` and ``bn``."""

    def __init__(self, in_ch: int, out_ch: int, kernel: tuple[int, int], relu: bool = True):
        super().__init__()
        padding = ((kernel[0] - 1) // 2, (kernel[1] - 1) // 2)
        self.conv = nn.Conv2d(in_ch, out_ch, kernel, padding=padding, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.conv(x))
        return F.relu(x) if self.relu else x


class CPFE(nn.Module):
    def __init__(self, in_ch: int, filters: int):
        super().__init__()
        self.conv1x1 = nn.Conv2d(in_ch, filters, 1, bias=False)
        for rate in CPFE_RATES:
            setattr(self, f"atrous{rate}", nn.Conv2d(in_ch, filters, 3, padding=rate, dilation=rate, bias=False))
        self.bn = nn.BatchNorm2d(4 * filters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        branches = [self.conv1x1(x)] + [getattr(self, f"atrous{r}")(x) for r in CPFE_RATES]
        return F.relu(self.bn(torch.cat(branches, dim=1)))


class ChannelAttention(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.squeeze = nn.Linear(channels, max(1, channels // 4))
        self.excite = nn.Linear(max(1, channels // 4), channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weights = torch.sigmoid(self.excite(F.relu(self.squeeze(x.mean(dim=(2, 3))))))
        return x * weights[:, :, None, None]


class SpatialAttention(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        k, hidden = ATTENTION_KERNEL, max(1, channels // 2)
        self.branch1_a = ConvBNReLU(channels, hidden, (1, k))
        self.branch1_b = ConvBNReLU(hidden, 1, (k, 1), relu=False)
        self.branch2_a = ConvBNReLU(channels, hidden, (k, 1))
        self.branch2_b = ConvBNReLU(hidden, 1, (1, k), relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.branch1_b(self.branch1_a(x)) + self.branch2_b(self.branch2_a(x)))


def upsample(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if x.shape[2:] == like.shape[2:]:
        return x
    return F.interpolate(x, size=like.shape[2:], mode="bilinear", align_corners=False)


class PFADecoder(nn.Module):
    def __init__(self, tap_channels: list[int], width: float):
        super().__init__()
        low, cpfe = scaled_channels(64, width), scaled_channels(32, width)
        for level, channels in zip((3, 4, 5), tap_channels[2:]):
            setattr(self, f"c{level}_cpfe", CPFE(channels, cpfe))
        self.channel_attention = ChannelAttention(12 * cpfe)
        self.c345 = ConvBNReLU(12 * cpfe, low, (1, 1))
        self.c1 = ConvBNReLU(tap_channels[0], low, (3, 3))
        self.c2 = ConvBNReLU(tap_channels[1], low, (3, 3))
        self.c12 = ConvBNReLU(2 * low, low, (3, 3))
        self.spatial_attention = SpatialAttention(low)
        self.out = nn.Conv2d(2 * low, 1, 3, padding=1)

    def forward(self, c1, c2, c3, c4, c5) -> torch.Tensor:
        levels = [getattr(self, f"c{level}_cpfe")(tap) for level, tap in zip((3, 4, 5), (c3, c4, c5))]
        high = self.channel_attention(torch.cat([upsample(h, c3) for h in levels], dim=1))
        high = upsample(self.c345(high), c1)
        c1 = self.c1(c1)
        low = self.c12(torch.cat([c1, upsample(self.c2(c2), c1)], dim=1))
        low = low * self.spatial_attention(high)
        return self.out(torch.cat([low, high], dim=1))


class PFA(nn.Module):
    """PFA on a ResNet backbone; attributes ``encoder`` and ``decoder`` as the
    Flax module's, the encoder with torchvision names."""

    def __init__(self, backbone: str = "resnet50", width: float = 1.0):
        super().__init__()
        self.encoder = ResNet(backbone, 3, None, width=width)
        expansion = 1 if RESNET_LAYOUT[backbone][0] == "basic" else 4
        taps = [scaled_channels(64, width)] + [scaled_channels(64 * 2**s, width) * expansion for s in range(4)]
        self.decoder = PFADecoder(taps, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return upsample(self.decoder(*self.encoder.taps(x)), x)


class SaliencyAugmented(nn.Module):
    """Twin of ``SaliencyAugmentedNet.apply``: BGR frames (N, 3, H, W), 0..255."""

    caffe_mean: torch.Tensor  # buffers, registered in __init__
    rgb_mean: torch.Tensor
    rgb_std: torch.Tensor

    def __init__(self, network: nn.Module, saliency: PFA | None):
        super().__init__()
        self.network, self.saliency = network, saliency
        self.register_buffer("caffe_mean", torch.tensor(CAFFE_BGR_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_RGB_STD).view(1, 3, 1, 1))

    def forward(self, frames_bgr: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        rgb = (frames_bgr.flip(1) / 255.0 - self.rgb_mean) / self.rgb_std
        if self.saliency is None:
            return self.network(rgb), torch.ones(rgb.shape[0], dtype=torch.bool)
        maps = torch.sigmoid(self.saliency(frames_bgr - self.caffe_mean))
        produced = maps.sum(dim=(1, 2, 3)) >= SALIENCY_THRESHOLD * maps.shape[2] * maps.shape[3]
        maps = torch.where(produced[:, None, None, None], maps, torch.zeros_like(maps))
        return self.network(torch.cat([rgb, maps], dim=1)), produced


def load_exported(model: nn.Module, state: dict) -> nn.Module:
    """Load ``selfcam_jax.pretrained.export_state_dict`` output into a twin;
    every tensor must be used and only BatchNorm's step counters may be left
    out (Flax keeps none)."""
    tensors = {key: torch.from_numpy(value.copy()) for key, value in state.items()}
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    missing = [key for key in missing if not key.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"state dict does not fit {type(model).__name__}: missing {missing}, unexpected {unexpected}")
    return model.eval()
