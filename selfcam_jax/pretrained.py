"""torchvision-format state dicts <-> Flax variables for the ResNets,
MobileNetV2 and the PFA saliency net (docs/networks.md).

``import_state_dict`` fills a freshly initialised Flax variable tree from a
PyTorch state dict with torchvision's names (``conv1.weight``,
``layer1.0.bn1.running_mean``, ``features.3.conv.1.0.weight``...). The
ImageNet classifier (``fc.*`` / ``classifier.*``) is dropped and the six action
heads keep their fresh initialisation, unless the state dict carries heads
itself (``heads.pan_dir.weight``..., as ``export_state_dict`` writes them).

RGB stem -> 4 channels: the imported 3-channel stem kernel is kept for R, G, B
and the saliency channel's slice is set to zero (``saliency_init="zeros"``,
the default), so the imported net computes exactly what the ImageNet net
computes on RGB until training moves that slice (its gradient is not zero: it
is the saliency map times the upstream gradient). ``saliency_init="mean"``
starts it at the mean of the three RGB slices instead.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from flax.core import unfreeze

from selfcam_jax.nets.mobilenet import MobileNetV2
from selfcam_jax.nets.pfa import PFA
from selfcam_jax.nets.resnet import MultiHeadResNet
from validation.problems import ProblemList, bad_input

SALIENCY_INITS = ("zeros", "mean")
IGNORED_PREFIXES = ("fc.", "classifier.")  # ImageNet classifiers: replaced by the heads
STEM_KEYS = ("conv1.weight", "features.0.0.weight", "encoder.conv1.weight")

StateDict = dict[str, np.ndarray]
LayerPath = tuple[str, ...]


# Parts a state dict may leave out; they keep their fresh initialisation.
OPTIONAL_PARTS = ("heads", "decoder")  # the six action heads; the PFA decoder


@dataclass(frozen=True)
class ImportReport:
    loaded: int  # torch tensors copied into Flax variables
    fresh: tuple[str, ...]  # optional parts the state dict did not hold (still fresh)
    ignored: tuple[str, ...]  # torch keys not used (ImageNet classifier, counters)
    stem_expanded: bool  # the RGB stem was widened to 4 channels


# ---------------------------------------------------------------- file reading


def load_state_dict_file(path: str | Path) -> StateDict:
    """A state dict from ``.safetensors`` (no torch needed) or ``.pth``/``.pt``
    (needs torch; read with ``weights_only=True``). A checkpoint wrapping it
    under "state_dict" or "model", or with DataParallel's "module." prefix, is
    unwrapped."""
    path = Path(path)
    if not path.is_file():
        raise bad_input(path, "no such file (expected a .pth or .safetensors state dict)")
    if path.suffix == ".safetensors":
        from safetensors.numpy import load_file

        raw: Mapping[str, Any] = load_file(str(path))
    elif path.suffix in (".pth", ".pt"):
        raw = _load_torch_file(path)
    else:
        raise bad_input(path, f"unknown extension {path.suffix!r}: use .pth, .pt or .safetensors")
    for wrapper in ("state_dict", "model"):
        if isinstance(raw.get(wrapper), Mapping):
            raw = raw[wrapper]
    state = {key.removeprefix("module."): _to_numpy(value) for key, value in raw.items()}
    return {key: value for key, value in state.items() if value is not None}


def _load_torch_file(path: Path) -> Mapping[str, Any]:
    try:
        import torch
    except ImportError:
        raise bad_input(
            path, "reading .pth needs torch (pip install torch); or convert the file to .safetensors"
        ) from None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a bad file
        raise bad_input(path, f"not a readable PyTorch state dict: {error}") from error


def _to_numpy(value: Any) -> np.ndarray | None:
    """Tensors -> float32/int arrays; non-tensor entries (e.g. metadata) -> None."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().float().numpy() if value.is_floating_point() else value.detach().cpu().numpy()
    if not isinstance(value, np.ndarray):
        return None
    return value.astype(np.float32) if np.issubdtype(value.dtype, np.floating) else value


# ------------------------------------------------------------------ key names


def _resnet_names(path: LayerPath) -> str:
    """('layer1_0', 'downsample_bn') -> 'layer1.0.downsample.1'."""
    names = []
    for part in path:
        part = re.sub(r"^(layer\d+)_(\d+)$", r"\1.\2", part)
        names.append({"downsample_conv": "downsample.0", "downsample_bn": "downsample.1"}.get(part, part))
    return ".".join(names)


def _mobilenet_names(path: LayerPath, params: Mapping[str, Any]) -> str:
    """('features_3', 'depthwise', 'conv') -> 'features.3.conv.1.0'."""
    block, rest = path[0], path[1:]
    index = block.removeprefix("features_")
    if rest[0] in ("conv", "bn"):  # the stem and the last 1×1 conv
        return f"features.{index}.{'0' if rest[0] == 'conv' else '1'}"
    offset = 1 if "expand" in params[block] else 0
    position = {"expand": 0, "depthwise": offset, "project_conv": offset + 1, "project_bn": offset + 2}[rest[0]]
    suffix = "" if rest[0].startswith("project") else (".0" if rest[1] == "conv" else ".1")
    return f"features.{index}.conv.{position}{suffix}"


def torch_name(model: nn.Module, path: LayerPath, params: Mapping[str, Any]) -> str:
    """The torchvision-format key prefix of the Flax layer at ``path``."""
    if path[0] == "heads":
        return ".".join(path)
    if isinstance(model, MultiHeadResNet):
        return _resnet_names(path[1:])  # drop "backbone": torchvision keys have no prefix
    if isinstance(model, MobileNetV2):
        return _mobilenet_names(path, params)
    if isinstance(model, PFA) and model.backbone != "vgg16":
        if path[0] == "encoder":
            return "encoder." + _resnet_names(path[1:])
        return ".".join(path)  # the decoder's names are the torch twin's
    raise TypeError(f"no torchvision name mapping for {type(model).__name__}")


def _layers(params: Mapping[str, Any], path: LayerPath = ()) -> Iterator[tuple[LayerPath, Mapping]]:
    """Every Flax layer (a dict holding "kernel" or "scale") with its path."""
    if "kernel" in params or "scale" in params:
        yield path, params
        return
    for name, child in params.items():
        yield from _layers(child, path + (name,))


def _get(tree: Mapping[str, Any], path: LayerPath) -> Mapping[str, Any]:
    for part in path:
        tree = tree[part]
    return tree


# ----------------------------------------------------------- tensor layouts


def _torch_tensors(layer: Mapping[str, Any], stats: Mapping[str, Any] | None) -> dict[str, np.ndarray]:
    """One Flax layer as torch tensors, keyed by torch's parameter suffix."""
    if "scale" in layer:  # BatchNorm
        return {
            "weight": np.asarray(layer["scale"]),
            "bias": np.asarray(layer["bias"]),
            "running_mean": np.asarray(stats["mean"]),
            "running_var": np.asarray(stats["var"]),
        }
    kernel = np.asarray(layer["kernel"])
    # Flax conv (kh, kw, in, out) -> torch (out, in, kh, kw); Dense (in, out) -> (out, in).
    tensors = {"weight": kernel.transpose(3, 2, 0, 1) if kernel.ndim == 4 else kernel.T}
    if "bias" in layer:
        tensors["bias"] = np.asarray(layer["bias"])
    return tensors


def _flax_value(name: str, torch_value: np.ndarray) -> np.ndarray:
    """The inverse of ``_torch_tensors`` for one tensor."""
    if name == "weight" and torch_value.ndim == 4:
        return torch_value.transpose(2, 3, 1, 0)
    if name == "weight" and torch_value.ndim == 2:
        return torch_value.T
    return torch_value


# torch suffix -> (variable collection, Flax name) for BatchNorm layers.
BN_NAMES = {
    "weight": ("params", "scale"),
    "bias": ("params", "bias"),
    "running_mean": ("batch_stats", "mean"),
    "running_var": ("batch_stats", "var"),
}


def export_state_dict(model: nn.Module, variables: Mapping[str, Any]) -> StateDict:
    """Flax variables -> a torchvision-format state dict (heads under
    ``heads.<name>``), e.g. to run the same weights in PyTorch."""
    params, stats = variables["params"], variables.get("batch_stats", {})
    state: StateDict = {}
    for path, layer in _layers(params):
        prefix = torch_name(model, path, params)
        layer_stats = _get(stats, path) if "scale" in layer else None
        for suffix, value in _torch_tensors(layer, layer_stats).items():
            state[f"{prefix}.{suffix}"] = value
    return state


# -------------------------------------------------------------------- import


def expand_stem(kernel: np.ndarray, in_channels: int, saliency_init: str) -> np.ndarray:
    """An RGB stem kernel (out, 3, kh, kw) widened to ``in_channels`` = 4."""
    if saliency_init not in SALIENCY_INITS:
        raise ValueError(f"saliency_init must be one of {SALIENCY_INITS}, got {saliency_init!r}")
    extra = in_channels - kernel.shape[1]
    fill = np.zeros_like(kernel[:, :1]) if saliency_init == "zeros" else kernel.mean(axis=1, keepdims=True)
    return np.concatenate([kernel] + [fill] * extra, axis=1)


def import_state_dict(
    model: nn.Module,
    variables: Mapping[str, Any],
    state: StateDict,
    source: str = "state dict",
    saliency_init: str = "zeros",
) -> tuple[dict[str, Any], ImportReport]:
    """Copy ``state`` into a copy of ``variables`` (from ``init_variables``).
    Every backbone tensor must be present with the right shape; problems are
    collected and raised together as BadInput naming ``source`` and the key."""
    target = jax.tree.map(np.asarray, unfreeze(variables))
    params, stats = target["params"], target.get("batch_stats", {})
    state = _as_model_keys(model, state)
    problems, used = ProblemList(source), set()
    fresh = tuple(
        part for part in OPTIONAL_PARTS if part in params and not any(key.startswith(part + ".") for key in state)
    )
    stem_expanded = False
    for path, layer in _layers(params):
        if path[0] in fresh:
            continue
        prefix = torch_name(model, path, params)
        layer_stats = _get(stats, path) if "scale" in layer else None
        for suffix, expected in _torch_tensors(layer, layer_stats).items():
            key = f"{prefix}.{suffix}"
            if key not in state:
                problems.add(f"missing from the state dict (is it a torchvision-format {_arch_label(model)}?)", key=key)
                continue
            value = state[key]
            if key in STEM_KEYS and value.ndim == 4 and value.shape[1] < expected.shape[1]:
                value, stem_expanded = expand_stem(value, expected.shape[1], saliency_init), True
            if value.shape != expected.shape:
                problems.add(f"shape {tuple(value.shape)} does not fit the model's {tuple(expected.shape)}", key=key)
                continue
            used.add(key)
            _put(layer, layer_stats, suffix, _flax_value(suffix, value))
    ignored = tuple(sorted(set(state) - used))
    for key in ignored:
        if not (key.startswith(IGNORED_PREFIXES) or key.endswith("num_batches_tracked")):
            problems.add("not a tensor of this model (wrong architecture or width?)", key=key)
    problems.raise_if_any()
    return target, ImportReport(len(used), fresh, ignored, stem_expanded)


def _as_model_keys(model: nn.Module, state: StateDict) -> StateDict:
    """A plain torchvision ResNet state dict given for a PFA net is its
    backbone: its keys move under ``encoder.`` (the decoder stays fresh)."""
    if not isinstance(model, PFA) or any(key.startswith(("encoder.", "decoder.")) for key in state):
        return state
    return {(key if key.startswith(IGNORED_PREFIXES) else "encoder." + key): value for key, value in state.items()}


def _put(layer: dict, stats: dict | None, suffix: str, value: np.ndarray) -> None:
    if "scale" in layer:
        collection, name = BN_NAMES[suffix]
        (layer if collection == "params" else stats)[name] = value
    else:
        layer["kernel" if suffix == "weight" else "bias"] = value


def _arch_label(model: nn.Module) -> str:
    if isinstance(model, PFA):
        return f"PFA-{model.backbone}"
    return type(model).__name__


def load_pretrained(
    model: nn.Module, variables: Mapping[str, Any], path: str | Path, saliency_init: str = "zeros"
) -> tuple[dict[str, Any], ImportReport]:
    """``import_state_dict`` from a ``.pth`` / ``.safetensors`` file."""
    return import_state_dict(model, variables, load_state_dict_file(path), str(path), saliency_init)
