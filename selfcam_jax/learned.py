"""The learned policy (SPEC §10): a trained checkpoint folder -> a callable
``policy(frame_bgr, zoom_level=None) -> Action``.

The frame, of any size, is resized to the network's square input exactly as
the training pipeline resizes it (``cv2.INTER_AREA``) and run, together with
its mirror image, through the frozen saliency net and the frame-to-action net.
The mirror's head outputs, read back through the flip, are averaged with the
frame's (``mirror_averaged``), and the six heads are decoded into an Action
(directions as the network chose them, magnitudes at their bin centres); an
axis whose decoded move is smaller than one magnitude bin counts as settled
(``SETTLE_BANDS``). Given the rig's zoom level, a zoom step is cut to the
levels there are: at level 16 "zoom in by 3" is no move, so the loop can
converge there. The offsets are normalised image offsets: the night loop
turns them into gimbal targets through the rig's calibration
(``Calibration.offset_to_target``), so one model serves any camera and head.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from validation.problems import bad_input
from rig.zoom import clamp_level, window_fraction
from selfcam_jax.action import Action, DeadBands
from selfcam_jax.binning import MAGNITUDE_HEADS, BinSpec, actions_from_outputs
from selfcam_jax.nets import SaliencyAugmentedNet, build_frame_to_action, build_saliency

MODEL_JSON = "model.json"
VARIABLES = "model"

# The net cannot tell offsets apart inside its first magnitude bin (x: 1/30,
# y: 1/15 of the half-frame; at 128 px input SPEC §3's x dead-band is one
# pixel), so a move that decodes to the first bin is "no movement" and the loop
# settles instead of dithering around the centre. Zoom: within one level, as
# the classical policy.
SETTLE_BANDS = DeadBands(x=1.0 / 30.0, y=1.0 / 15.0, zoom=1)


@dataclass(frozen=True)
class Analysis:
    action: Action
    saliency: np.ndarray | None  # the thresholded map, S×S float in [0, 1]; None without saliency
    produced: bool


def resize_frame(frame_bgr: np.ndarray, size: int, zoom_level: int | None = None,
                 source_width: int | None = None) -> np.ndarray:
    """Any H×W×3 uint8 BGR frame -> size×size, as the training pipeline does.

    Training frames at zoom level n are centred crops of level-0 images
    ``source_width`` pixels wide, so they hold (1 − n/20)·source_width pixels
    across, upscaled: the more zoom, the softer. Given the rig's level, the
    frame is first brought to that width, so the net sees the sharpness it
    learned for that level (a sharp frame reads as "not zoomed in yet")."""
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 BGR frame, got {frame_bgr.dtype} "
                         f"{frame_bgr.shape}")
    if zoom_level is not None and source_width:
        height, width = frame_bgr.shape[:2]
        across = max(1, round(source_width * window_fraction(zoom_level)))
        if across < width:
            frame_bgr = cv2.resize(frame_bgr, (across, max(1, round(across * height / width))),
                                   interpolation=cv2.INTER_AREA)
    return cv2.resize(frame_bgr, (size, size), interpolation=cv2.INTER_AREA)


class LearnedPolicy:
    """A trained saliency + frame-to-action model, ready for the night loop."""

    name = "learned"

    def __init__(self, description: dict[str, Any], model: SaliencyAugmentedNet, variables: dict,
                 folder: Path, settle: DeadBands = SETTLE_BANDS):
        self.description = description
        self.model = model
        self.variables = variables
        self.folder = folder
        self.settle = settle
        self.model_id = str(description["model_id"])
        self.image_size = int(description["image_size"])
        self.head_kind = str(description["head_kind"])
        self.source_width = description.get("source_width")  # width of the training images
        self.bins = BinSpec(**description.get("bins", {}))
        self._forward = jax.jit(self._outputs)

    @classmethod
    def from_checkpoint(cls, folder: str | Path, settle: DeadBands = SETTLE_BANDS) -> "LearnedPolicy":
        folder = Path(folder)
        described = folder / MODEL_JSON
        if not described.is_file():
            raise FileNotFoundError(f"{folder} is not a trained model: no {MODEL_JSON} "
                                    f"(train one with `selfcam train`)")
        try:
            description = json.loads(described.read_text())
        except json.JSONDecodeError as error:
            raise bad_input(described, f"not valid JSON: {error}") from None
        model = model_from_description(description)
        from selfcam_jax.train import load_variables  # orbax restore, shared with training
        variables = load_variables(folder / VARIABLES)
        return cls(description, model, variables, folder, settle)

    def _outputs(self, variables: dict, frames: jax.Array):
        x, produced = self.model.inputs(variables, frames)
        outputs = self.model.network.apply(variables["network"], x, train=False)
        saliency = x[..., 3] if self.model.saliency is not None else jnp.zeros(x.shape[:3])
        return outputs, produced, saliency

    def predict_batch(self, frames: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Head outputs, "saliency produced" and the maps for N×S×S×3 frames."""
        outputs, produced, saliency = self._forward(self.variables, jnp.asarray(frames))
        return jax.tree.map(np.asarray, outputs), np.asarray(produced), np.asarray(saliency)

    def analyse(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Analysis:
        """The action for one frame; ``zoom_level`` (the rig's) when known."""
        frame = resize_frame(frame_bgr, self.image_size, zoom_level, self.source_width)
        outputs, produced, saliency = self.predict_batch(np.stack([frame, frame[:, ::-1]]))
        averaged = mirror_averaged(outputs, self.head_kind)
        action = settled_actions(averaged, self.bins, self.head_kind, produced[:1], self.settle)[0]
        if zoom_level is not None:
            action = within_zoom_range(action, zoom_level, self.settle)
        return Analysis(action, saliency[0] if self.model.saliency is not None else None,
                        bool(produced[0]))

    def __call__(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Action:
        # The network infers the zoom step from the frame alone (thesis 3.1.1);
        # the rig's level sets how sharp the frame is made (resize_frame) and
        # which zoom steps there are (within_zoom_range).
        return self.analyse(frame_bgr, zoom_level).action


def settled_actions(outputs: dict[str, np.ndarray], bins: BinSpec, head_kind: str,
                    produced: np.ndarray | None = None, settle: DeadBands = SETTLE_BANDS
                    ) -> list[Action]:
    """The heads' Actions, with a move inside ``settle`` turned into "no movement"."""
    return [Action.from_offsets(a.dx, a.dy, a.dz, settle, a.saliency_found)
            for a in actions_from_outputs(outputs, bins, head_kind, produced)]


def mirror_averaged(outputs: dict[str, np.ndarray], head_kind: str) -> dict[str, np.ndarray]:
    """The head outputs of frame 0 averaged with those of frame 1, its mirror
    image, read back through the flip: its pan direction classes swap, the
    rest (magnitudes are unsigned) stay. Class heads are averaged as
    probabilities and handed back as log-probabilities, so decoding takes
    them as it takes logits; regression magnitudes are averaged as values.
    Training flips half the frames, so both views are ones the net knows, and
    the average is steadier in the loop than either (docs/training.md); the
    policy also becomes exactly mirror-symmetric."""
    averaged = {}
    for name, value in outputs.items():
        value = np.asarray(value, np.float64)
        if name in MAGNITUDE_HEADS and head_kind != "classification":
            averaged[name] = value[:1] / 2 + value[1:2] / 2
            continue
        probabilities = _softmax(value)
        mirrored = probabilities[1][::-1] if name == "pan_dir" else probabilities[1]
        averaged[name] = np.log(np.maximum(probabilities[:1] / 2 + mirrored[None] / 2, 1e-300))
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


def model_from_description(description: dict[str, Any]) -> SaliencyAugmentedNet:
    bins = BinSpec(**description.get("bins", {}))
    saliency_cfg = description.get("saliency")
    saliency = None
    if saliency_cfg:
        saliency = build_saliency(saliency_cfg["backbone"], float(saliency_cfg["width"]))
    network = build_frame_to_action(description["arch"], int(description["in_channels"]),
                                    description["head_kind"], float(description["width"]), bins)
    return SaliencyAugmentedNet(network, saliency)
