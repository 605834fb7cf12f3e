"""Policies map a frame to an Action (docs/conventions.md, Public contracts).

``load_policy("classical")`` is the rule-based policy, finding plant pixels
by colour thresholds; ``load_policy("classical-pixels")`` the same policy
finding them with the plant-pixel classifier shipped beside it (measured, not
yet the default: docs/real-plants.md); ``load_policy(path)``
loads a trained checkpoint directory; ``load_policy()`` loads the model shipped
with the package. Every policy is a callable ``policy(frame_bgr, zoom_level=None)``;
``zoom_level`` is the rig's current level when it knows it (a learned model may
ignore it: the thesis network infers the zoom step from the frame alone).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from selfcam_jax.action import Action

SHIPPED_MODEL_DIR = Path(__file__).parent / "shipped"
CLASSICAL_NAMES = ("classical", "classical-pixels")


@runtime_checkable
class Policy(Protocol):
    name: str
    model_id: str

    def __call__(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Action: ...


def load_policy(name_or_path: str | Path | None = None) -> Policy:
    if name_or_path in CLASSICAL_NAMES:
        from selfcam_jax.classical import ClassicalPolicy
        from selfcam_jax.plant_pixels import load_plant_pixels

        return ClassicalPolicy(pixels=load_plant_pixels() if name_or_path == "classical-pixels" else None)
    path = SHIPPED_MODEL_DIR if name_or_path is None else Path(name_or_path)
    from selfcam_jax.learned import LearnedPolicy

    return LearnedPolicy.from_checkpoint(path)
