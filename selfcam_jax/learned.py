"""The learned policy (docs/conventions.md, Public contracts): a trained model
folder -> a callable ``policy(frame_bgr, zoom_level=None) -> Action``.

The frame, of any size, is resized to the network's square input exactly as
the training pipeline resizes it (``cv2.INTER_AREA``) and run, together with
its mirror image, through the frozen saliency net and the frame-to-action net;
the outputs become an Action through ``selfcam_jax.decode`` (mirror averaging,
settling inside the first magnitude bin, the zoom step cut to the rig's
levels), the one route ``selfcam eval`` scores too (``decide_batch``). The
offsets are normalised image offsets: the night loop turns them into gimbal
targets through the rig's calibration (``Calibration.offset_to_target``), so
one model serves any camera and head. Loading (``selfcam_jax.checkpoint``)
never imports training.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from rig.zoom import window_fraction
from selfcam_jax.action import Action, DeadBands
from selfcam_jax.binning import BinSpec
from selfcam_jax.checkpoint import load_for_inference, read_description
from selfcam_jax.decode import SETTLE_BANDS, decide, with_mirrors
from selfcam_jax.nets import SaliencyAugmentedNet, inference_compiler_options, keep_inference_memory


@dataclass(frozen=True)
class Analysis:
    action: Action
    saliency: np.ndarray | None  # the thresholded map, S×S float in [0, 1]; None without saliency
    produced: bool


def resize_frame(
    frame_bgr: np.ndarray, size: int, zoom_level: int | None = None, source_width: int | None = None
) -> np.ndarray:
    """Any H×W×3 uint8 BGR frame -> size×size, as the training pipeline does.

    Training frames at zoom level n are centred crops of level-0 images
    ``source_width`` pixels wide, so they hold (1 − n/20)·source_width pixels
    across, upscaled: the more zoom, the softer. Given the rig's level, the
    frame is first brought to that width, so the net sees the sharpness it
    learned for that level (a sharp frame reads as "not zoomed in yet")."""
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 BGR frame, got {frame_bgr.dtype} {frame_bgr.shape}")
    if zoom_level is not None and source_width:
        height, width = frame_bgr.shape[:2]
        across = max(1, round(source_width * window_fraction(zoom_level)))
        if across < width:
            frame_bgr = cv2.resize(
                frame_bgr, (across, max(1, round(across * height / width))), interpolation=cv2.INTER_AREA
            )
    return cv2.resize(frame_bgr, (size, size), interpolation=cv2.INTER_AREA)


class LearnedPolicy:
    """A trained saliency + frame-to-action model, ready for the night loop."""

    name = "learned"

    def __init__(
        self,
        description: dict[str, Any],
        model: SaliencyAugmentedNet,
        variables: dict,
        folder: Path,
        settle: DeadBands = SETTLE_BANDS,
    ):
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
        self._forward = jax.jit(self._outputs, compiler_options=inference_compiler_options())
        keep_inference_memory()  # else on a CPU each frame faults XLA's working memory in afresh

    @classmethod
    def from_checkpoint(cls, folder: str | Path, settle: DeadBands = SETTLE_BANDS) -> LearnedPolicy:
        folder = Path(folder)
        description = read_description(folder)
        return cls(description, *load_for_inference(folder, description), folder, settle)

    def _outputs(self, variables: dict, frames: jax.Array):
        x, produced = self.model.inputs(variables, frames)
        outputs = self.model.network.apply(variables["network"], x, train=False)
        saliency = x[..., 3] if self.model.in_channels == 4 else jnp.zeros(x.shape[:3])
        return outputs, produced, saliency

    def predict_batch(self, frames: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Head outputs, "saliency produced" and the maps for N×S×S×3 frames."""
        outputs, produced, saliency = self._forward(self.variables, jnp.asarray(frames))
        return jax.tree.map(np.asarray, outputs), np.asarray(produced), np.asarray(saliency)

    def decide_batch(
        self, frames_bgr: Sequence[np.ndarray], zoom_levels: Sequence[int | None]
    ) -> tuple[list[Action], dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """The policy's Actions for frames of any size, given the rig's zoom
        level of each (None where unknown), in one forward pass; also the
        network's own head outputs, "saliency produced" and the maps of the
        frames themselves (without their mirrors)."""
        frames = np.stack(
            [
                resize_frame(frame, self.image_size, level, self.source_width)
                for frame, level in zip(frames_bgr, zoom_levels, strict=True)
            ]
        )
        outputs, produced, saliency = self.predict_batch(with_mirrors(frames))
        actions = decide(outputs, produced, self.bins, self.head_kind, zoom_levels, self.settle)
        count = len(frames)
        return actions, {k: v[:count] for k, v in outputs.items()}, produced[:count], saliency[:count]

    def analyse(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Analysis:
        """The action for one frame; ``zoom_level`` (the rig's) when known."""
        (action,), _, produced, saliency = self.decide_batch([frame_bgr], [zoom_level])
        return Analysis(action, saliency[0] if self.model.in_channels == 4 else None, bool(produced[0]))

    def __call__(self, frame_bgr: np.ndarray, zoom_level: int | None = None) -> Action:
        # The network infers the zoom step from the frame alone (thesis 3.1.1);
        # the rig's level sets how sharp the frame is made (resize_frame) and
        # which zoom steps there are (selfcam_jax.decode.within_zoom_range).
        return self.analyse(frame_bgr, zoom_level).action
