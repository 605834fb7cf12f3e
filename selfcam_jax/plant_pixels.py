"""Plant pixels: a small per-pixel classifier fitted on the simulated rig's
training worlds, meant to tell plant from not-plant where colour thresholds
alone cannot (a green pot, a stake, a sheet's edge). The classical policy
uses it when given one (``load_policy("classical-pixels")``); it is not the
default, since it takes smooth drawn leaves for plastic (docs/real-plants.md).

Each pixel of the policy's working frame (``selfcam_jax.classical.WORK_WIDTH``
across) is described by ``FEATURES``: its colour with the frame's white
balance and without it, how much greener it is than what is around it, how
textured its neighbourhood is, and the rig's zoom level (a leaf zoomed in is
smoother and larger than one seen from afar). A two-layer perceptron maps
those to the probability that the pixel is a plant's. The weights are plain
arrays; inference is numpy alone, so the classical policy stays free of JAX.

``python -m scripts.fit_plant_pixels`` is the recipe that fits and ships them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.files import atomic_open, atomic_write_text
from selfcam_jax.classical import SURFACE_BLUR_PX, excess_green, local_median, sobel_gradient

SHIPPED_PIXELS = Path(__file__).parent / "plant-pixels"  # beside shipped/, which ship_model.py swaps whole
TOP_ZOOM_LEVEL = 16  # the zoom feature is the level over this: 0 to 1 across the lens's range

# One name per feature plane, in the order ``pixel_features`` stacks them.
# "balanced": with the frame's grey-world white balance; "as it came": without.
FEATURES = (
    "excess green, balanced",
    "excess green, as it came",
    "hue cosine, balanced",
    "hue sine, balanced",
    "hue cosine, as it came",
    "hue sine, as it came",
    "saturation, balanced",
    "saturation, as it came",
    "value, balanced",
    "value, as it came",
    "Lab a*, balanced",
    "Lab b*, balanced",
    "excess green over its local median, balanced",
    "excess green over its local median, as it came",
    "excess green ridge (over a 2-px blur), balanced",
    "excess green ridge (over a 2-px blur), as it came",
    "excess green, 3x3 maximum",
    "grain (gradient over brightness), 5-px mean",
    "flatness (gradient of a blurred copy over brightness), 9-px mean",
    "value's standard deviation, 7-px window",
    "excess green, 15-px mean",
    "excess green, 41-px mean",
    "excess green, 81-px mean",
    "grain, 41-px mean",
    "grain, 81-px mean",
    "zoom level",
)
# Window sides are given at the working width, 640 px, and scaled with the frame.
_REFERENCE_WIDTH = 640


@dataclass(frozen=True)
class PlantPixels:
    """The fitted classifier: feature standardisation, the perceptron's layers,
    and the hysteresis thresholds the mask is grown with."""

    mean: np.ndarray  # (features,)
    scale: np.ndarray  # (features,)
    weights: tuple[np.ndarray, ...]  # (in, out) per layer, ReLU between, the last to one logit
    biases: tuple[np.ndarray, ...]
    strong: float  # a pixel at least this likely a plant's anchors the mask ...
    faint: float  # ... and pixels at least this likely that touch an anchor join it
    model_id: str  # names the fit in the policy's model id

    def probability(self, balanced: np.ndarray, as_it_came: np.ndarray, zoom_level: int) -> np.ndarray:
        """float32 (height, width): each pixel's probability of being a plant's."""
        features = pixel_features(balanced, as_it_came, zoom_level)
        height, width, count = features.shape
        return self.probability_of(features.reshape(-1, count)).reshape(height, width)

    def probability_of(self, features: np.ndarray) -> np.ndarray:
        """float32 (n,): the probability for rows of features, (n, len(FEATURES))."""
        hidden = (features - self.mean) / self.scale
        for weight, bias in zip(self.weights[:-1], self.biases[:-1]):
            hidden = np.maximum(hidden @ weight + bias, 0.0)
        logit = (hidden @ self.weights[-1] + self.biases[-1])[:, 0]
        return (1.0 / (1.0 + np.exp(-np.clip(logit, -30, 30)))).astype(np.float32)

    def candidates(
        self, balanced: np.ndarray, as_it_came: np.ndarray, zoom_level: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Boolean (anchors, joiners) for the mask's hysteresis."""
        probability = self.probability(balanced, as_it_came, zoom_level)
        anchors = cv2.morphologyEx(
            (probability >= self.strong).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)
        )
        return anchors > 0, probability >= self.faint


def pixel_features(balanced: np.ndarray, as_it_came: np.ndarray, zoom_level: int) -> np.ndarray:
    """float32 (height, width, len(FEATURES)) for two BGR uint8 copies of one
    frame, with the white balance and without it, at the working size."""
    width = balanced.shape[1]
    exg, exg_raw = excess_green(balanced), excess_green(as_it_came)
    hsv, hsv_raw = cv2.cvtColor(balanced, cv2.COLOR_BGR2HSV), cv2.cvtColor(as_it_came, cv2.COLOR_BGR2HSV)
    lab = cv2.cvtColor(balanced, cv2.COLOR_BGR2LAB).astype(np.float32)
    gray = cv2.cvtColor(balanced, cv2.COLOR_BGR2GRAY).astype(np.float32)
    brightness = gray + 1.0
    grain = sobel_gradient(gray) / brightness
    flatness = sobel_gradient(cv2.GaussianBlur(gray, (0, 0), SURFACE_BLUR_PX)) / brightness
    value = hsv[..., 2].astype(np.float32) / 255
    planes = [
        exg,
        exg_raw,
        *_hue_circle(hsv),
        *_hue_circle(hsv_raw),
        hsv[..., 1].astype(np.float32) / 255,
        hsv_raw[..., 1].astype(np.float32) / 255,
        value,
        hsv_raw[..., 2].astype(np.float32) / 255,
        (lab[..., 1] - 128) / 128,
        (lab[..., 2] - 128) / 128,
        exg - local_median(exg),
        exg_raw - local_median(exg_raw),
        exg - cv2.GaussianBlur(exg, (0, 0), 2.0),
        exg_raw - cv2.GaussianBlur(exg_raw, (0, 0), 2.0),
        cv2.dilate(exg, np.ones((3, 3), np.uint8)),
        _box_mean(grain, 5, width),
        _box_mean(flatness, 9, width),
        np.sqrt(np.maximum(_box_mean(value**2, 7, width) - _box_mean(value, 7, width) ** 2, 0.0)),
        _box_mean(exg, 15, width),
        _box_mean(exg, 41, width),
        _box_mean(exg, 81, width),
        _box_mean(grain, 41, width),
        _box_mean(grain, 81, width),
        np.full(exg.shape, zoom_level / TOP_ZOOM_LEVEL, np.float32),
    ]
    return np.stack(planes, axis=-1).astype(np.float32)


def _hue_circle(hsv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hue as a point on the circle: red at 0° and 360° are one colour."""
    angle = hsv[..., 0].astype(np.float32) * (np.pi / 90)  # OpenCV hue units are degrees / 2
    return np.cos(angle), np.sin(angle)


def _side(pixels_at_reference: int, width: int) -> int:
    return 2 * max(1, round(pixels_at_reference * width / _REFERENCE_WIDTH) // 2) + 1


def _box_mean(plane: np.ndarray, pixels_at_reference: int, width: int) -> np.ndarray:
    side = _side(pixels_at_reference, width)
    return cv2.blur(plane, (side, side), borderType=cv2.BORDER_REFLECT)


# -- the shipped file -------------------------------------------------------------------


def save_plant_pixels(folder: Path, pixels: PlantPixels, recipe: dict[str, object]) -> None:
    """Write ``weights.npz`` and ``recipe.json`` (how it was fitted, and its
    scores) into ``folder``, each through a temporary file and a rename."""
    arrays = {"mean": pixels.mean, "scale": pixels.scale}
    arrays |= {f"weight{index}": weight for index, weight in enumerate(pixels.weights)}
    arrays |= {f"bias{index}": bias for index, bias in enumerate(pixels.biases)}
    with atomic_open(folder / "weights.npz", "wb") as handle:
        np.savez(handle, **arrays)
    card = {"model_id": pixels.model_id, "strong": pixels.strong, "faint": pixels.faint, "features": FEATURES}
    atomic_write_text(folder / "recipe.json", json.dumps(card | {"recipe": recipe}, indent=2) + "\n")


class PlantPixelsError(ValueError):
    """A plant-pixels folder that cannot be loaded; the message names the file."""


def load_plant_pixels(folder: Path = SHIPPED_PIXELS) -> PlantPixels:
    """The classifier saved in ``folder`` (the one shipped with the package by default)."""
    weights_path, card_path = folder / "weights.npz", folder / "recipe.json"
    for path in (weights_path, card_path):
        if not path.is_file():
            raise PlantPixelsError(f"{path}: missing (fit one with python -m scripts.fit_plant_pixels)")
    card = json.loads(card_path.read_text())
    if tuple(card.get("features", ())) != FEATURES:
        raise PlantPixelsError(f"{card_path}: 'features' are not the {len(FEATURES)} this version computes")
    with np.load(weights_path) as arrays:
        layers = sum(1 for name in arrays.files if name.startswith("weight"))
        weights = tuple(arrays[f"weight{index}"].astype(np.float32) for index in range(layers))
        biases = tuple(arrays[f"bias{index}"].astype(np.float32) for index in range(layers))
        mean, scale = arrays["mean"].astype(np.float32), arrays["scale"].astype(np.float32)
    if weights[0].shape[0] != len(FEATURES) or mean.shape != (len(FEATURES),):
        raise PlantPixelsError(
            f"{weights_path}: the first layer takes {weights[0].shape[0]} features, not {len(FEATURES)}"
        )
    return PlantPixels(mean, scale, weights, biases, float(card["strong"]), float(card["faint"]), str(card["model_id"]))
