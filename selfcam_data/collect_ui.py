"""The operator at the terminal for ``selfcam collect`` on a real rig: jog keys
(single key presses from a terminal, or one key a line from a script or pipe)
move the head while a live preview image file shows the frame, a cross at the
centre and the zoom window being chosen. The capture protocol it serves is
selfcam_data/collect.py."""

from __future__ import annotations

import os
import select
import termios
import tty
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Protocol

import cv2
import numpy as np

from rig.files import atomic_write_image
from rig.gimbals.base import LimitError
from rig.rig import Pose, Rig
from rig.zoom import Z_MAX, window_fraction
from selfcam_data.collect import Centring, CollectionAborted

STEP_SIZES = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)  # degrees per jog key press
MOVES = {
    "up": (0, 1),
    "w": (0, 1),
    "down": (0, -1),
    "s": (0, -1),
    "left": (-1, 0),
    "a": (-1, 0),
    "right": (1, 0),
    "d": (1, 0),
}
HELP_LINE = "arrows/WASD move, +/- step size, z/x zoom preview in/out, Enter accepts, q quits"


class KeySource(Protocol):
    def next_key(self) -> str:
        """The next key: 'up', 'down', 'left', 'right', 'enter', or the character typed."""


class LineKeys:
    """Keys from a stream that is not a terminal, one per line (``right``, ``d``,
    ``+``, ``enter`` or an empty line, ``q``), so the program can be scripted."""

    def __init__(self, stream: IO[str]):
        self.stream = stream

    def next_key(self) -> str:
        line = self.stream.readline()
        if not line:
            raise CollectionAborted("the key input ended before the object was centred")
        key = line.strip().lower()
        return key or "enter"


class TerminalKeys:
    """Single key presses from a terminal in cbreak mode (arrow keys arrive as
    escape sequences). Use as a context manager so the terminal is restored."""

    ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}

    def __init__(self, stream: IO[str]):
        self.fd = stream.fileno()
        self._saved = None

    def __enter__(self) -> TerminalKeys:
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        return self

    def __exit__(self, *exc) -> None:
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)

    def next_key(self) -> str:
        char = os.read(self.fd, 1).decode(errors="replace")
        if char == "\x1b" and self._more():
            sequence = os.read(self.fd, 2).decode(errors="replace")
            return self.ARROWS.get(sequence[-1:], "escape")
        if char in ("\r", "\n"):
            return "enter"
        if char == "\x04":  # Ctrl-D
            raise CollectionAborted("input closed")
        return char.lower()

    def _more(self) -> bool:
        return bool(select.select([self.fd], [], [], 0.05)[0])


@contextmanager
def keys_from(stream: IO[str]) -> Iterator[KeySource]:
    """Key presses from a terminal, else key lines from a script or pipe."""
    if stream.isatty():
        with TerminalKeys(stream) as keys:
            yield keys
    else:
        yield LineKeys(stream)


class TerminalOperator:
    """A person centring the object with jog keys while watching ``preview``,
    an image file rewritten (atomically, so a viewer never reads half of it)
    after every key: the live frame, a cross at the centre and the n × 5 %
    crop of the zoom level being previewed, with what is outside it dimmed."""

    def __init__(
        self, keys: KeySource, preview: Path, say: Callable[[str], None] = print, step: float = 1.0, zoom: int = 0
    ):
        self.keys = keys
        self.preview = Path(preview)
        self.say = say
        self.step_index = int(np.argmin([abs(s - step) for s in STEP_SIZES]))
        self.zoom = zoom

    @property
    def step(self) -> float:
        return STEP_SIZES[self.step_index]

    def centre(self, rig: Rig, object_id: str) -> Centring:
        self.say(f"centre {object_id} and pick its zoom: {HELP_LINE}; the preview is {self.preview}")
        pose = rig.move_to(*rig.gimbal.position(), 0)
        while True:
            write_preview(self.preview, rig.frame(), pose, self.zoom, self.step)
            key = self.keys.next_key()
            if key == "enter":
                self.say(f"{object_id}: centred at pan {pose.pan:+.3f}°, tilt {pose.tilt:+.3f}°, zoom {self.zoom}")
                return Centring(pose.pan, pose.tilt, self.zoom)
            pose = self._apply(key, rig, pose)

    def _apply(self, key: str, rig: Rig, pose: Pose) -> Pose:
        if key in MOVES:
            east, north = MOVES[key]
            try:
                return rig.move_to(pose.pan + east * self.step, pose.tilt + north * self.step, 0)
            except LimitError as error:
                self.say(f"not moved: {error}")
        elif key in ("+", "="):
            self.step_index = min(self.step_index + 1, len(STEP_SIZES) - 1)
            self.say(f"step {self.step}°")
        elif key in ("-", "_"):
            self.step_index = max(self.step_index - 1, 0)
            self.say(f"step {self.step}°")
        elif key in ("z", "x"):
            self.zoom = min(max(self.zoom + (1 if key == "z" else -1), 0), Z_MAX)
            self.say(f"zoom preview {self.zoom} ({self.zoom * 5} % crop from each edge)")
        elif key == "q":
            raise CollectionAborted("the operator quit")
        else:
            self.say(f"unknown key {key!r}: {HELP_LINE}")
        return pose

    def rotate(self, object_id: str, angle: int, angles: int) -> None:
        self.say(
            f"turn {object_id} by {360 // angles}° where it stands (angle {angle + 1} of {angles}), "
            f"then press Enter (q quits)"
        )
        while (key := self.keys.next_key()) != "enter":
            if key == "q":
                raise CollectionAborted("the operator quit")


def write_preview(path: Path, frame: np.ndarray, pose: Pose, zoom: int, step: float) -> None:
    """The live view with the zoom window and a status line, at most 1280 wide."""
    scale = min(1.0, 1280 / frame.shape[1])
    image = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else frame.copy()
    height, width = image.shape[:2]
    keep = window_fraction(zoom)
    x0, y0 = round(width * (1 - keep) / 2), round(height * (1 - keep) / 2)
    outside = np.ones((height, width), bool)
    outside[y0 : height - y0, x0 : width - x0] = False
    image[outside] = (image[outside] * 0.45).astype(np.uint8)
    cv2.rectangle(image, (x0, y0), (width - x0 - 1, height - y0 - 1), (0, 255, 255), 1)
    cx, cy, arm = width // 2, height // 2, max(6, width // 40)
    cv2.line(image, (cx - arm, cy), (cx + arm, cy), (0, 0, 255), 1)
    cv2.line(image, (cx, cy - arm), (cx, cy + arm), (0, 0, 255), 1)
    status = f"pan {pose.pan:+.2f}  tilt {pose.tilt:+.2f}  step {step:g}  zoom {zoom}"
    cv2.putText(
        image,
        status,
        (6, max(14, height // 20)),
        cv2.FONT_HERSHEY_SIMPLEX,
        max(0.35, width / 1600),
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    atomic_write_image(path, image)
