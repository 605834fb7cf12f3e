"""A tiny labelled data set in the layout `selfcam synth` writes (labels.csv,
images/<scene>/..., masks/ mirroring images/), drawn with OpenCV in
milliseconds: each frame shows one subject (a green blob "plant" or a red
box "object") on a textured background, exactly where its label says, so the
tests can check that every augmentation moves the labels with the pixels."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from rig.zoom import framing_level
from selfcam_data.labels import LabelRow, write_labels
from selfcam_jax.config import TrainConfig, load_config


def draw_frame(
    rng: np.random.Generator, width: int, height: int, dx: float, dy: float, radius: int, is_plant: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(BGR frame, 0/255 mask) with the subject's box centred at offset (dx, dy)."""
    frame = rng.integers(40, 200, (height // 4 + 1, width // 4 + 1, 3)).astype(np.uint8)
    frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_NEAREST)
    u = round(width / 2 + dx * width / 2)
    v = round(height / 2 - dy * height / 2)
    mask = np.zeros((height, width), np.uint8)
    if is_plant:
        cv2.circle(mask, (u, v), radius, 255, -1)
        colour = (40, 180, 60)
    else:
        cv2.rectangle(mask, (u - radius, v - radius), (u + radius, v + radius), 255, -1)
        colour = (40, 40, 200)
    frame[mask > 0] = colour
    return frame, mask


def drawn_label(
    dx: float,
    dy: float,
    width: int,
    height: int,
    image: str,
    object_id: str,
    scene_id: str,
    is_plant: bool,
    zoom: int,
    source: str,
) -> LabelRow:
    """The label of a frame ``draw_frame`` drew: the drawn centre, rounded to the pixel as drawn."""
    x_px = round(width / 2 + dx * width / 2) - width / 2
    y_px = -(round(height / 2 - dy * height / 2) - height / 2)
    return LabelRow.from_pixels(
        x_px=x_px,
        y_px=y_px,
        width=width,
        height=height,
        image=image,
        object_id=object_id,
        scene_id=scene_id,
        subset="train",
        is_plant=is_plant,
        zoom=zoom,
        source=source,
    )


def make_dataset(
    folder: Path,
    objects: int = 8,
    views: int = 6,
    width: int = 96,
    height: int = 54,
    seed: int = 0,
    test_objects: int = 2,
) -> Path:
    """Write the data set and return its labels.csv. Every third view is
    close to the centre (so zoom labels apply); the last ``test_objects``
    objects form the test subset."""
    rng = np.random.default_rng(seed)
    rows = []
    for index in range(objects):
        scene = f"scene{index // 2}"
        object_id = f"obj{index}"
        is_plant = index % 2 == 0
        radius = int(rng.integers(4, 9))
        subset = "test" if index >= objects - test_objects else "train"
        optimal = framing_level(2 * radius / width, 2 * radius / height, 0)
        for view in range(views):
            spread = 0.08 if view % 3 == 0 else 0.7
            dx, dy = (float(v) for v in rng.uniform(-spread, spread, 2))
            frame, mask = draw_frame(rng, width, height, dx, dy, radius, is_plant)
            relative = Path("images") / scene / f"{object_id}_{view}.png"
            for root, image in (("images", frame), ("masks", mask)):
                path = folder / root / scene / relative.name
                path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(path), image)
            row = drawn_label(dx, dy, width, height, relative.as_posix(), object_id, scene, is_plant, optimal, "sim")
            rows.append(replace(row, subset=subset, true_dx=row.dx, true_dy=row.dy))
    csv_path = folder / "labels.csv"
    write_labels(csv_path, rows)
    return csv_path


# A training preset shrunk to 32 px and 1/16 width, for these data sets.
TINY_PRESET = """
[data]
labels = "{labels}"
image_size = 32
batch_size = 4
workers = 1

[saliency]
enabled = {saliency}
backbone = "resnet18"
width = 0.0625
epochs = 1
batch_size = 4

[network]
arch = "resnet18"
width = 0.0625

[train]
epochs = {epochs}
lr = 0.02
"""


def tiny_config(folder: Path, labels: Path, saliency: bool = False, epochs: int = 2) -> TrainConfig:
    """The tiny preset written to ``folder/tiny.toml`` and loaded."""
    path = folder / "tiny.toml"
    path.write_text(TINY_PRESET.format(labels=labels, saliency="true" if saliency else "false", epochs=epochs))
    return load_config(path)
