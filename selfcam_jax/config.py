"""Training presets (``configs/train/*.toml``): one TOML file names the data,
the two networks and both training stages. Every key is checked; every
problem names the file, line, ``[section] key = value`` and what is allowed.

    [data]      labels, val_fraction, image_size, batch_size, oversample_plants, workers, seed
    [augment]   flip, brightness, contrast, saturation, hue, zoom_crop, zoom_gate_x, zoom_gate_y
    [saliency]  enabled, backbone, width, epochs, lr, momentum, batch_size, pretrained, from_run
    [network]   arch, width, head_kind, pretrained
    [train]     epochs, lr, momentum, decay_at, decay, seed, dtype, max_class_weight

Relative paths are relative to the preset file's folder.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from validation.problems import ProblemList, bad_input
from selfcam_jax.data import AugmentConfig
from selfcam_jax.nets import ARCHITECTURES, HEAD_KINDS, SALIENCY_BACKBONES


@dataclass(frozen=True)
class DataSection:
    labels: str = ""
    val_fraction: float = 0.25
    image_size: int = 224
    batch_size: int = 16
    oversample_plants: bool = True
    workers: int = 2
    seed: int = 0


@dataclass(frozen=True)
class SaliencySection:
    enabled: bool = True
    backbone: str = "resnet50"
    width: float = 1.0
    epochs: int = 10
    lr: float = 1e-2  # the PFA authors' SGD
    momentum: float = 0.9
    batch_size: int = 16
    pretrained: str = ""  # torchvision weights for the backbone (transfer learning)
    from_run: str = ""  # a run folder whose trained saliency net to reuse (no saliency stage)


@dataclass(frozen=True)
class NetworkSection:
    arch: str = "resnet101"
    width: float = 1.0
    head_kind: str = "classification"
    pretrained: str = ""  # torchvision weights (.pth / .safetensors)


@dataclass(frozen=True)
class TrainSection:
    epochs: int = 20
    lr: float = 1e-3
    momentum: float = 0.5
    decay_at: float = 0.5  # share of the epochs after which the lr drops
    decay: float = 0.1
    seed: int = 0
    dtype: str = "float32"  # compute dtype: float32 or bfloat16 (accelerators)
    max_class_weight: float = 0.0  # cap on the inverse-support class weights; 0 = none (SPEC §4)


@dataclass(frozen=True)
class TrainConfig:
    name: str = "model"
    data: DataSection = field(default_factory=DataSection)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    saliency: SaliencySection = field(default_factory=SaliencySection)
    network: NetworkSection = field(default_factory=NetworkSection)
    train: TrainSection = field(default_factory=TrainSection)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def with_changes(self, **sections: dict[str, Any]) -> "TrainConfig":
        """A copy with some keys of some sections replaced: ``data={"labels": ...}``."""
        changed = {name: dataclasses.replace(getattr(self, name), **values)
                   for name, values in sections.items()}
        return dataclasses.replace(self, **changed)


SECTIONS = {"data": DataSection, "augment": AugmentConfig, "saliency": SaliencySection,
            "network": NetworkSection, "train": TrainSection}
CHOICES = {("saliency", "backbone"): SALIENCY_BACKBONES, ("network", "arch"): ARCHITECTURES,
           ("network", "head_kind"): HEAD_KINDS, ("train", "dtype"): ("float32", "bfloat16")}
POSITIVE = {("data", "image_size"), ("data", "batch_size"), ("data", "workers"),
            ("saliency", "width"), ("saliency", "batch_size"), ("network", "width"),
            ("saliency", "lr"), ("train", "lr"), ("train", "epochs")}
FRACTIONS = {("data", "val_fraction"), ("train", "decay_at"), ("train", "decay"),
             ("saliency", "momentum"), ("train", "momentum"), ("augment", "zoom_gate_x"),
             ("augment", "zoom_gate_y"), ("augment", "brightness"), ("augment", "contrast"),
             ("augment", "saturation"), ("augment", "hue")}
PATHS = {("data", "labels"), ("saliency", "pretrained"), ("saliency", "from_run"),
         ("network", "pretrained")}


def _key_line(text: str, section: str, key: str | None) -> int | None:
    """Line of ``[section]`` (or of ``key =`` inside it), for messages."""
    current = ""
    for number, line in enumerate(text.splitlines(), start=1):
        header = re.match(r"^\s*\[\s*([A-Za-z0-9_-]+)\s*\]", line)
        if header:
            current = header.group(1)
            if key is None and current == section:
                return number
        elif current == section and key and re.match(rf"^\s*{re.escape(key)}\s*=", line):
            return number
    return None


def _check_value(section: str, key: str, value: Any, default: Any) -> str:
    """'' when ``value`` is allowed for [section] key, else what is allowed."""
    wanted = type(default)
    if wanted is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, wanted) or (wanted is int and isinstance(value, bool)):
        return f"must be {'true or false' if wanted is bool else 'a ' + wanted.__name__}"
    if (section, key) in CHOICES and value not in CHOICES[section, key]:
        return f"must be one of {', '.join(CHOICES[section, key])}"
    if (section, key) in POSITIVE and value <= 0:
        return "must be greater than 0"
    if (section, key) in FRACTIONS and not 0 <= value <= 1:
        return "must be in [0, 1]"
    if wanted in (int, float) and value < 0:
        return "must not be negative"
    return ""


def parse_config(document: dict[str, Any], text: str, path: Path) -> TrainConfig:
    problems = ProblemList(str(path))
    sections: dict[str, Any] = {}
    for name, value in document.items():
        if name not in SECTIONS:
            problems.add(f"unknown section [{name}]; allowed: {', '.join(SECTIONS)}",
                         line=_key_line(text, name, None))
        elif not isinstance(value, dict):
            problems.add("must be a table", key=name)
    for name, cls in SECTIONS.items():
        table = document.get(name, {})
        if not isinstance(table, dict):
            continue
        defaults = cls()
        values = {}
        for key, value in table.items():
            line = _key_line(text, name, key)
            if key not in {f.name for f in dataclasses.fields(cls)}:
                allowed = ", ".join(f.name for f in dataclasses.fields(cls))
                problems.add(f"unknown key; allowed in [{name}]: {allowed}", line=line,
                             key=f"[{name}] {key}", value=value)
                continue
            message = _check_value(name, key, value, getattr(defaults, key))
            if message:
                problems.add(message, line=line, key=f"[{name}] {key}", value=value)
                continue
            if (name, key) in PATHS and value:
                value = str((path.parent / value).resolve()) if not Path(value).is_absolute() else value
            values[key] = float(value) if isinstance(getattr(defaults, key), float) else value
        sections[name] = cls(**values)
    problems.raise_if_any()
    return TrainConfig(name=path.stem, **sections)


def load_config(path: str | Path) -> TrainConfig:
    """Read and check a training preset (module doc)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise bad_input(path, "training preset not found (see configs/train/)") from None
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise bad_input(path, f"TOML syntax error: {error}") from None
    return parse_config(document, text, path)


def config_to_toml(config: TrainConfig) -> str:
    """The config as TOML, for the run folder and the shipped model."""
    lines = [f"# selfcam training preset {config.name!r}, as run"]
    for name in SECTIONS:
        lines.append(f"\n[{name}]")
        for key, value in dataclasses.asdict(getattr(config, name)).items():
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def config_from_toml_text(text: str, source: Path) -> TrainConfig:
    """Parse a config written by ``config_to_toml`` (a run folder's or the
    shipped model's), keeping the recorded name."""
    config = parse_config(tomllib.loads(text), text, source)
    match = re.match(r"# selfcam training preset '([^']*)'", text)
    return dataclasses.replace(config, name=match.group(1)) if match else config
