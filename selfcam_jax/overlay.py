"""Drawing a policy's decision on its frame: the saliency map as a tint and
the move as an arrow from the image centre to where the subject is."""

from __future__ import annotations

import cv2
import numpy as np

from selfcam_jax.action import Action


def draw_prediction(frame_bgr: np.ndarray, action: Action, saliency: np.ndarray | None = None) -> np.ndarray:
    """A copy of the frame with the (resized) saliency map tinted red, the
    centre cross, the arrow (dx, dy in normalised offsets, docs/conventions.md, Offsets) and the
    zoom step as text."""
    image = frame_bgr.copy()
    height, width = image.shape[:2]
    if saliency is not None:
        heat = cv2.resize(saliency.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
        tint = np.zeros_like(image)
        tint[..., 2] = 255
        alpha = (0.5 * np.clip(heat, 0, 1))[..., None]
        image = (image * (1 - alpha) + tint * alpha).astype(np.uint8)
    centre = (width // 2, height // 2)
    scale = max(1, round(min(width, height) / 200))
    cv2.drawMarker(image, centre, (255, 255, 255), cv2.MARKER_CROSS, 12 * scale, scale)
    target = (round(centre[0] + action.dx * width / 2), round(centre[1] - action.dy * height / 2))
    if target != centre:
        cv2.arrowedLine(image, centre, target, (0, 255, 255), 2 * scale, cv2.LINE_AA, tipLength=0.15)
    text = "converged" if action.converged else f"zoom {action.dz:+d}"
    cv2.putText(
        image, text, (8 * scale, 20 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (255, 255, 255), scale, cv2.LINE_AA
    )
    return image
