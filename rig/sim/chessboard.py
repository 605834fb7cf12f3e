"""A printed calibration chessboard for the simulated world (thesis figure 5.2:
9×6 inner corners, 24.5 mm squares), lying on the bench on a sheet of paper
with a white margin, as a lab would lay one out. It is a sprite like the
plants and props, so the world renders it with the same exact homography."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from rig.calibration import geometry
from rig.sim.world import Lighting, Placed, World

# Few texels, so the board is always magnified on screen, never minified: the
# world minifies a sprite from a mipmap level picked by its longest on-screen
# side, and the foreshortened rows of a board lying on the bench were then
# under-filtered, which moved detected corners by up to ±0.25 px (0.21 px RMS
# against 0.03 px now). Bilinear magnification of a square-aligned checker
# keeps every corner exactly where it is.
TEXELS_PER_SQUARE = 8


@dataclass(frozen=True)
class Chessboard:
    """``columns``×``rows`` inner corners, so (columns+1)×(rows+1) squares."""

    columns: int = 9
    rows: int = 6
    square_m: float = 0.0245
    margin_squares: float = 1.0  # white paper around the squares (OpenCV needs a quiet border)

    def sprite(self, day: int = 0) -> tuple[np.ndarray, tuple[float, float]]:
        image = _sprite(self)
        squares_w = self.columns + 1 + 2 * self.margin_squares
        squares_h = self.rows + 1 + 2 * self.margin_squares
        return image, (squares_w * self.square_m, squares_h * self.square_m)


@functools.lru_cache(maxsize=8)
def _sprite(board: Chessboard) -> np.ndarray:
    """BGRA paper: black and white squares inside a white margin, fully opaque."""
    n = TEXELS_PER_SQUARE
    margin = round(board.margin_squares * n)
    squares = (np.add.outer(np.arange(board.rows + 1), np.arange(board.columns + 1)) % 2).astype(np.uint8)
    pattern = np.kron(squares, np.ones((n, n), np.uint8))
    paper = np.full((pattern.shape[0] + 2 * margin, pattern.shape[1] + 2 * margin), 235, np.uint8)
    paper[margin : margin + pattern.shape[0], margin : margin + pattern.shape[1]] = np.where(pattern, 235, 20)
    return np.dstack([paper, paper, paper, np.full_like(paper, 255)])


def with_chessboard(world: World, board: Chessboard, x: float, y: float, angle: float = 0.0) -> World:
    """A copy of ``world`` with ``board`` lying at (x, y) metres on the bench,
    turned by ``angle`` radians, on top of everything else, in even light
    (a calibration is made under controlled light)."""
    placed = Placed("chessboard", board, x, y, angle, layer=max((p.layer for p in world.things), default=0) + 1)
    return World(world.config, world.seed, [*world.things, placed], Lighting())


def board_in_front(world: World, board: Chessboard, pan: float, tilt: float) -> World:
    """``world`` with the board on the bench where the optical axis at (pan,
    tilt) meets it, squared up to the camera (rows run left to right in view)."""
    direction = geometry.camera_to_world(pan, tilt)[:, 2]
    if direction[2] >= -1e-3:
        raise ValueError(f"pan {pan}°, tilt {tilt}° looks above the bench; tilt down to see the board")
    reach = world.config.rig_height_m / -direction[2]
    return with_chessboard(world, board, direction[0] * reach, direction[1] * reach, -math.radians(pan))
