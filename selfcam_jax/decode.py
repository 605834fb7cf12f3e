"""The one route from the network's six head outputs to the Action a learned
policy returns; the night's policy (``LearnedPolicy``), ``selfcam eval`` and
the shipped model's reports all decode through ``decide``, so what is scored
is what the rig runs.

1. **Mirror averaging**: every frame is run together with its mirror image;
   the mirror's outputs, read back through the flip, are averaged with the
   frame's (``mirror_averaged``).
2. **Network decode** (``selfcam_jax.binning.actions_from_outputs``):
   directions as the network chose them, magnitudes at their bin centres.
3. **Settling**: an axis whose move is inside ``SETTLE_BANDS`` is "no movement".
4. **Zoom range**: given the rig's zoom level, a zoom step is cut to the
   levels there are (``within_zoom_range``): at level 16 "zoom in by 3" is no
   move, so the loop can converge there.

Everything works on batches: N frames and their N mirrors in one forward pass.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.zoom import clamp_level
from selfcam_jax.action import Action, DeadBands
from selfcam_jax.binning import MAGNITUDE_HEADS, BinSpec, actions_from_outputs

# The net cannot tell offsets apart inside its first magnitude bin (x: 1/30,
# y: 1/15 of the half-frame; at 128 px input the x dead-band of
# docs/conventions.md, Actions and dead-bands, is one pixel), so a move that
# decodes to the first bin is "no movement" and the loop settles instead of
# dithering around the centre. Zoom: within one level, as the classical policy.
SETTLE_BANDS = DeadBands(x=1.0 / 30.0, y=1.0 / 15.0, zoom=1)


def with_mirrors(frames: np.ndarray) -> np.ndarray:
    """N×S×S×3 frames followed by their N mirror images: the batch ``decide`` decodes."""
    return np.concatenate([frames, frames[:, :, ::-1]])


def mirror_averaged(outputs: dict[str, np.ndarray], head_kind: str) -> dict[str, np.ndarray]:
    """The head outputs of N frames (the first half of each array) averaged
    with those of their mirror images (the second half), read back through
    the flip: the pan direction classes swap, the rest (magnitudes are
    unsigned) stay. Class heads are averaged as probabilities and handed back
    as log-probabilities, so decoding takes them as it takes logits;
    regression magnitudes are averaged as values. Training flips half the
    frames, so both views are ones the net knows, and the average is steadier
    in the loop than either (docs/training.md); the policy also becomes
    exactly mirror-symmetric."""
    averaged = {}
    for name, value in outputs.items():
        value = np.asarray(value, np.float64)
        half = value.shape[0] // 2
        if name in MAGNITUDE_HEADS and head_kind != "classification":
            averaged[name] = value[:half] / 2 + value[half:] / 2
            continue
        probabilities = _softmax(value)
        mirrored = probabilities[half:, ::-1] if name == "pan_dir" else probabilities[half:]
        averaged[name] = np.log(np.maximum(probabilities[:half] / 2 + mirrored / 2, 1e-300))
    return averaged


def _softmax(logits: np.ndarray) -> np.ndarray:
    exp = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return exp / exp.sum(axis=-1, keepdims=True)


def within_zoom_range(action: Action, zoom_level: int, settle: DeadBands = SETTLE_BANDS) -> Action:
    """The action with its zoom step cut to the levels reachable from
    ``zoom_level``. The net asks for more zoom on a plant that is already at
    the last level (it cannot know the lens ends there); counting that as a
    move would keep the loop from ever converging."""
    dz = clamp_level(zoom_level + action.dz) - zoom_level
    if dz == action.dz:
        return action
    return Action.from_offsets(action.dx, action.dy, dz, settle, action.saliency_found)


def policy_actions(
    outputs: dict[str, np.ndarray],
    bins: BinSpec,
    head_kind: str,
    produced: np.ndarray | None = None,
    zoom_levels: Sequence[int | None] | None = None,
    settle: DeadBands = SETTLE_BANDS,
) -> list[Action]:
    """Steps 2–4 for (mirror-averaged) outputs of N frames; ``zoom_levels``:
    the rig's level for each frame, None where it is not known."""
    actions = [
        Action.from_offsets(a.dx, a.dy, a.dz, settle, a.saliency_found)
        for a in actions_from_outputs(outputs, bins, head_kind, produced)
    ]
    if zoom_levels is None:
        return actions
    return [
        action if level is None else within_zoom_range(action, int(level), settle)
        for action, level in zip(actions, zoom_levels, strict=True)
    ]


def decide(
    outputs: dict[str, np.ndarray],
    produced: np.ndarray,
    bins: BinSpec,
    head_kind: str,
    zoom_levels: Sequence[int | None] | None = None,
    settle: DeadBands = SETTLE_BANDS,
) -> list[Action]:
    """The whole route for the outputs of a ``with_mirrors`` batch of 2N frames:
    one Action per frame ("saliency found" is the frame's own, not its mirror's)."""
    half = np.asarray(produced).shape[0] // 2
    return policy_actions(
        mirror_averaged(outputs, head_kind), bins, head_kind, np.asarray(produced)[:half], zoom_levels, settle
    )
