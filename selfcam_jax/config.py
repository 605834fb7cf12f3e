"""Training presets (``configs/train/*.toml``): one TOML file names the data,
the two networks and both training stages. Every key is checked; every
problem names the file, line, ``[section] key = value`` and what is allowed
(``validation.toml``).

    [data]      labels, val_fraction, image_size, batch_size, oversample_plants, workers, seed
    [augment]   flip, brightness, contrast, saturation, hue, zoom_crop, zoom_gate_x, zoom_gate_y
    [saliency]  enabled, source, backbone, width, epochs, lr, momentum, batch_size, pretrained, from_run
    [network]   arch, width, head_kind, pretrained, pool
    [train]     epochs, lr, momentum, decay_at, decay, seed, dtype, max_class_weight

Relative paths are relative to the preset file's folder.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from selfcam_jax.data import AugmentConfig
from selfcam_jax.nets import ARCHITECTURES, HEAD_KINDS, POOLS, SALIENCY_BACKBONES, SALIENCY_SOURCES
from validation.problems import ProblemList, bad_input
from validation.toml import (
    Field,
    KeyLines,
    at_least,
    check_table,
    greater_than,
    in_range,
    one_of,
    parse_toml,
    read_toml,
    resolve,
)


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
    source: str = "net"  # the fourth channel: a PFA saliency net's map, or "vegetation" (no net, no stage)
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
    pool: str = "average"  # the heads read the average of the last features, or "moments": also where they are


@dataclass(frozen=True)
class TrainSection:
    epochs: int = 20
    lr: float = 1e-3
    momentum: float = 0.5
    decay_at: float = 0.5  # share of the epochs after which the lr drops
    decay: float = 0.1
    seed: int = 0
    dtype: str = "float32"  # compute dtype: float32 or bfloat16 (accelerators)
    max_class_weight: float = 0.0  # cap on the inverse-support class weights; 0 = none (the thesis's)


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

    def with_changes(self, **sections: dict[str, Any]) -> TrainConfig:
        """A copy with some keys of some sections replaced: ``data={"labels": ...}``."""
        changed = {name: dataclasses.replace(getattr(self, name), **values) for name, values in sections.items()}
        return dataclasses.replace(self, **changed)


SECTIONS = {
    "data": DataSection,
    "augment": AugmentConfig,
    "saliency": SaliencySection,
    "network": NetworkSection,
    "train": TrainSection,
}
CHOICES = {
    ("saliency", "source"): SALIENCY_SOURCES,
    ("saliency", "backbone"): SALIENCY_BACKBONES,
    ("network", "arch"): ARCHITECTURES,
    ("network", "head_kind"): HEAD_KINDS,
    ("network", "pool"): POOLS,
    ("train", "dtype"): ("float32", "bfloat16"),
}
POSITIVE = {
    ("data", "image_size"),
    ("data", "batch_size"),
    ("data", "workers"),
    ("saliency", "width"),
    ("saliency", "batch_size"),
    ("network", "width"),
    ("saliency", "lr"),
    ("train", "lr"),
    ("train", "epochs"),
}
FRACTIONS = {
    ("data", "val_fraction"),
    ("train", "decay_at"),
    ("train", "decay"),
    ("saliency", "momentum"),
    ("train", "momentum"),
    ("augment", "zoom_gate_x"),
    ("augment", "zoom_gate_y"),
    ("augment", "brightness"),
    ("augment", "contrast"),
    ("augment", "saturation"),
    ("augment", "hue"),
}
PATHS = {("data", "labels"), ("saliency", "pretrained"), ("saliency", "from_run"), ("network", "pretrained")}


def _field(section: str, key: str, default: Any) -> Field:
    """What [section] key may be: the type of its default, and its range or choices."""
    types = (int, float) if isinstance(default, float) else (type(default),)
    if (section, key) in CHOICES:
        check = one_of(*CHOICES[section, key])
    elif (section, key) in POSITIVE:
        check = greater_than(0)
    elif (section, key) in FRACTIONS:
        check = in_range(0, 1)
    elif isinstance(default, (int, float)) and not isinstance(default, bool):
        check = at_least(0)
    else:
        check = None
    return Field(types, default=default, check=check)


SCHEMAS: dict[str, dict[str, Field]] = {
    name: {f.name: _field(name, f.name, getattr(cls(), f.name)) for f in dataclasses.fields(cls)}
    for name, cls in SECTIONS.items()
}


def parse_config(document: dict[str, Any], text: str, path: Path) -> TrainConfig:
    problems = ProblemList(str(path))
    lines = KeyLines(text)
    for name, value in document.items():
        if name not in SECTIONS:
            problems.add(f"unknown section [{name}]; allowed: {', '.join(SECTIONS)}", line=lines.table_line(name))
        elif not isinstance(value, dict):
            problems.add("must be a table", line=lines.key_line("", 0, name), key=name, value=value)
    sections = {}
    for name, cls in SECTIONS.items():
        table = document.get(name, {})
        if isinstance(table, dict):
            checked = check_table(table, SCHEMAS[name], problems, lines, name, item=name)
            sections[name] = cls(**{key: _value(name, key, value, path) for key, value in checked.items()})
    problems.raise_if_any()
    return TrainConfig(name=path.stem, **sections)


def _value(section: str, key: str, value: Any, path: Path) -> Any:
    """A checked value as the config holds it: paths made absolute, whole numbers of float keys as floats."""
    if (section, key) in PATHS and value:
        return value if Path(value).is_absolute() else str(resolve(path, value).resolve())
    default = getattr(SECTIONS[section](), key)
    return float(value) if isinstance(default, float) else value


def load_config(path: str | Path) -> TrainConfig:
    """Read and check a training preset (module doc)."""
    path = Path(path)
    if not path.is_file():
        raise bad_input(path, "training preset not found (see configs/train/)")
    document, text = read_toml(path)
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
    config = parse_config(parse_toml(text, str(source)), text, source)
    match = re.match(r"# selfcam training preset '([^']*)'", text)
    return dataclasses.replace(config, name=match.group(1)) if match else config
