"""Offsets <-> (direction, magnitude bin) for the six heads (docs/conventions.md, Bins and heads).

Directions are class indices 0 = negative, 1 = none, 2 = positive. Magnitude
bins are fixed-width: |dx| in [0, 1] over ``x_bins`` bins, |dy| over ``y_bins``,
|dz| one class per zoom step 0..``zoom_max``. A bin decodes to its centre, so
decoding loses at most half a bin width. An axis whose magnitude is below its
dead-band (``selfcam_jax.action.DeadBands``) has direction "none" and decodes to 0.

Every function takes NumPy or JAX arrays (also traced ones, so it can run inside
``jax.jit``) and returns the same kind.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rig.zoom import Z_MAX
from selfcam_jax.action import Action, DeadBands

DIRECTION_HEADS = ("pan_dir", "tilt_dir", "zoom_dir")
MAGNITUDE_HEADS = ("pan_mag", "tilt_mag", "zoom_mag")
HEAD_NAMES = DIRECTION_HEADS + MAGNITUDE_HEADS
NUM_DIRECTIONS = 3  # negative, none, positive
DIR_NEGATIVE, DIR_NONE, DIR_POSITIVE = 0, 1, 2

Array = Any  # numpy.ndarray or jax.Array


def _xp(*arrays: Array):
    """jax.numpy when any input is a JAX array (or tracer), else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


@dataclass(frozen=True)
class BinSpec:
    """How magnitudes are binned and where "no movement" ends (docs/conventions.md, Bins and heads)."""

    x_bins: int = 30
    y_bins: int = 15
    zoom_max: int = Z_MAX
    dead_bands: DeadBands = field(default_factory=DeadBands)

    def num_classes(self, head_kind: str = "classification") -> dict[str, int]:
        """Output width of each head: 3 per direction; bins (classification)
        or 1 scalar (regression) per magnitude."""
        if head_kind not in ("classification", "regression"):
            raise ValueError(f"head_kind must be 'classification' or 'regression', got {head_kind!r}")
        directions = {name: NUM_DIRECTIONS for name in DIRECTION_HEADS}
        if head_kind == "regression":
            return directions | {name: 1 for name in MAGNITUDE_HEADS}
        return directions | {"pan_mag": self.x_bins, "tilt_mag": self.y_bins, "zoom_mag": self.zoom_max + 1}


def direction_class(value: Array, band: float) -> Array:
    """Direction class of each value: none when |value| < band (docs/conventions.md, Actions and dead-bands)."""
    xp = _xp(value)
    value = xp.asarray(value)
    positive = xp.where(value > 0, DIR_POSITIVE, DIR_NEGATIVE)
    return xp.where(xp.abs(value) < band, DIR_NONE, positive).astype(xp.int32)


def direction_sign(direction: Array) -> Array:
    """Class index 0/1/2 -> -1/0/+1."""
    xp = _xp(direction)
    return xp.asarray(direction).astype(xp.int32) - 1


def magnitude_bin(magnitude: Array, bins: int) -> Array:
    """Bin index of |value| over [0, 1] in ``bins`` equal bins; values beyond 1
    (a subject at the very edge) fall into the last bin."""
    xp = _xp(magnitude)
    index = xp.floor(xp.abs(xp.asarray(magnitude, dtype=xp.float32)) * bins)
    return xp.clip(index, 0, bins - 1).astype(xp.int32)


def bin_centre(index: Array, bins: int) -> Array:
    xp = _xp(index)
    return (xp.asarray(index).astype(xp.float32) + 0.5) / bins


def _check_finite(**values: Array) -> None:
    """Labels must be real numbers; concrete arrays only (tracers are skipped)."""
    for name, value in values.items():
        if isinstance(value, jax.core.Tracer):
            continue
        if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
            raise ValueError(f"{name} contains NaN or infinite values")


def encode(dx: Array, dy: Array, dz: Array, spec: BinSpec = BinSpec()) -> dict[str, Array]:
    """Classification targets for the six heads from offsets and zoom steps."""
    _check_finite(dx=dx, dy=dy, dz=dz)
    xp = _xp(dx, dy, dz)
    dz = xp.round(xp.asarray(dz, dtype=xp.float32))  # zoom moves in whole steps
    bands = spec.dead_bands
    return {
        "pan_dir": direction_class(dx, bands.x),
        "tilt_dir": direction_class(dy, bands.y),
        # Whole steps: |dz| <= band is "none", i.e. |dz| < band + 1/2.
        "zoom_dir": direction_class(dz, bands.zoom + 0.5),
        "pan_mag": magnitude_bin(dx, spec.x_bins),
        "tilt_mag": magnitude_bin(dy, spec.y_bins),
        "zoom_mag": xp.clip(xp.abs(dz), 0, spec.zoom_max).astype(xp.int32),
    }


def regression_targets(dx: Array, dy: Array, dz: Array, spec: BinSpec = BinSpec()) -> dict[str, Array]:
    """Targets for the regression variant: the same direction classes, and the
    magnitudes |dx|, |dy| (normalised, in [0, 1]) and |dz| (in zoom steps)."""
    targets = encode(dx, dy, dz, spec)
    xp = _xp(dx, dy, dz)
    targets["pan_mag"] = xp.clip(xp.abs(xp.asarray(dx, dtype=xp.float32)), 0.0, 1.0)
    targets["tilt_mag"] = xp.clip(xp.abs(xp.asarray(dy, dtype=xp.float32)), 0.0, 1.0)
    targets["zoom_mag"] = targets["zoom_mag"].astype(xp.float32)
    return targets


def decode(
    targets: Mapping[str, Array], spec: BinSpec = BinSpec(), head_kind: str = "classification"
) -> tuple[Array, Array, Array]:
    """(dx, dy, dz) from direction classes and magnitudes (bin indices for
    classification, scalars for regression). "none" decodes to 0."""
    xp = _xp(*targets.values())
    sign = {name: direction_sign(targets[name]) for name in DIRECTION_HEADS}
    if head_kind == "classification":
        pan = bin_centre(targets["pan_mag"], spec.x_bins)
        tilt = bin_centre(targets["tilt_mag"], spec.y_bins)
        zoom = xp.asarray(targets["zoom_mag"]).astype(xp.int32)
    else:
        pan = xp.clip(xp.asarray(targets["pan_mag"], dtype=xp.float32), 0.0, 1.0)
        tilt = xp.clip(xp.asarray(targets["tilt_mag"], dtype=xp.float32), 0.0, 1.0)
        zoom = xp.round(xp.clip(xp.asarray(targets["zoom_mag"]), 0, spec.zoom_max)).astype(xp.int32)
    return sign["pan_dir"] * pan, sign["tilt_dir"] * tilt, sign["zoom_dir"] * zoom


def predictions(outputs: Mapping[str, Array], head_kind: str = "classification") -> dict[str, Array]:
    """Head outputs (logits, or scalars for regression magnitudes) -> predicted
    direction classes and magnitudes, in the form ``decode`` takes."""
    xp = _xp(*outputs.values())
    chosen = {name: xp.argmax(outputs[name], axis=-1).astype(xp.int32) for name in DIRECTION_HEADS}
    for name in MAGNITUDE_HEADS:
        value = outputs[name]
        if head_kind == "classification":
            chosen[name] = xp.argmax(value, axis=-1).astype(xp.int32)
        else:
            chosen[name] = value  # regression heads output one scalar per frame
    return chosen


def decode_outputs(
    outputs: Mapping[str, Array], spec: BinSpec = BinSpec(), head_kind: str = "classification"
) -> tuple[Array, Array, Array]:
    """(dx, dy, dz) per frame from the network's six head outputs."""
    return decode(predictions(outputs, head_kind), spec, head_kind)


def actions_from_outputs(
    outputs: Mapping[str, Array],
    spec: BinSpec = BinSpec(),
    head_kind: str = "classification",
    saliency_found: Array | None = None,
) -> list[Action]:
    """One Action per frame. The directions are the network's own choices (not
    re-derived from the decoded offsets through the dead-bands, which would turn
    a "positive, bin 0" prediction into "none" whenever the bin centre sits on
    the dead-band edge)."""
    chosen = {k: np.asarray(v) for k, v in predictions(outputs, head_kind).items()}
    dx, dy, dz = (np.asarray(v) for v in decode(chosen, spec, head_kind))
    found = np.ones(dx.shape, bool) if saliency_found is None else np.asarray(saliency_found)
    signs = {name: direction_sign(chosen[name]) for name in DIRECTION_HEADS}
    return [
        Action(
            dx=float(dx[i]),
            dy=float(dy[i]),
            dz=int(dz[i]),
            pan_dir=int(signs["pan_dir"][i]),
            tilt_dir=int(signs["tilt_dir"][i]),
            zoom_dir=int(signs["zoom_dir"][i]),
            saliency_found=bool(found[i]),
        )
        for i in range(dx.shape[0])
    ]
