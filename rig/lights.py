"""The lamp that lights the bench for night imaging.

selfcam images at night, so the plants are dark until a lamp is on. A lab
switches its lamp one of three ways, each behind ``Lights``:

* ``BoardLamp``: an output of the gimbal's board (GRBL's flood coolant output,
  ``M8``/``M9``, or the project's sketch's ``O 1``/``O 0``: on the CNC Shield
  V3 both are the CoolEn pin, A3, which drives the lamp's relay). Every reset
  of the board switches it off; the drivers switch it back on after a reset
  they caused or saw.
* ``SerialRelay``: a USB relay module on its own serial port, sent a few bytes
  to close or open (e.g. the common LCUS-1 board: A0 01 01 A2 on, A0 01 00 A1 off).
* ``NoLamp``: the lab lights the bench itself.

The simulated rig's lamp (``rig.sim.devices.SimLamp``) makes its camera's
frames dark while it is off.
"""

from __future__ import annotations

import abc
from typing import Protocol

import serial

from validation.problems import BadInput, Problem


class LightsError(RuntimeError):
    """The lamp could not be switched."""


class Lights(abc.ABC):
    """Switch the lamp; ``is_on`` is what it was last switched to."""

    name = "lights"

    def __init__(self) -> None:
        self.is_on = False

    def switch(self, on: bool) -> None:
        self._switch(on)
        self.is_on = on

    @abc.abstractmethod
    def _switch(self, on: bool) -> None: ...

    @abc.abstractmethod
    def close(self) -> None:
        """Release the lamp's port, where it has one of its own."""


class NoLamp(Lights):
    name = "none"

    def _switch(self, on: bool) -> None:
        pass

    def close(self) -> None:
        pass


class LampOutput(Protocol):
    """A gimbal whose board has a lamp output."""

    def switch_lamp(self, on: bool) -> None: ...


class BoardLamp(Lights):
    """The lamp on the gimbal board's output; the gimbal's port is the lamp's."""

    name = "gimbal"

    def __init__(self, board: LampOutput):
        super().__init__()
        if not hasattr(board, "switch_lamp"):
            raise LightsError(f'the {type(board).__name__} has no lamp output: use switch = "relay" or "none"')
        self.board = board

    def _switch(self, on: bool) -> None:
        self.board.switch_lamp(on)

    def close(self) -> None:
        pass  # the port is the gimbal's, closed with it


def parse_hex_bytes(text: str) -> bytes:
    """'A0 01 01 A2' -> b'\\xa0\\x01\\x01\\xa2' (spaces optional)."""
    return bytes.fromhex(text.replace(" ", ""))


class SerialRelay(Lights):
    """A USB relay module on its own serial port: fixed bytes close and open it."""

    name = "relay"

    def __init__(self, port: str, on_bytes: bytes, off_bytes: bytes, baud: int = 9600, timeout: float = 2.0):
        super().__init__()
        self.port, self.on_bytes, self.off_bytes = port, on_bytes, off_bytes
        try:
            self._serial = serial.Serial(port, baud, timeout=timeout, write_timeout=timeout)
        except serial.SerialException as error:
            raise BadInput(
                [Problem("lights", f"cannot open the relay's port: {error}", key="relay_port", value=port)]
            ) from None

    def _switch(self, on: bool) -> None:
        try:
            self._serial.write(self.on_bytes if on else self.off_bytes)
            self._serial.flush()
        except (serial.SerialException, OSError) as error:
            raise LightsError(f"the relay on {self.port} did not take the command: {error}") from error

    def close(self) -> None:
        self._serial.close()
