"""One serial line to a gimbal board, shared by the GRBL and the sketch drivers.

What both protocols need from the port is the same: open it with an error
that names the port and how to find the right one, write bytes, read one line
before a deadline, and tell a lost link (USB unplugged, board power gone) from
a fault of the firmware. What each protocol says on that line stays in its
backend (``rig.gimbals.grbl``, ``rig.gimbals.sketch``).
"""

from __future__ import annotations

import time

import serial
import serial.tools.list_ports

from rig.gimbals.base import GimbalError

READ_SLICE_S = 0.05  # the port's own read timeout: no read ever blocks longer; waits loop to their deadline


class PortUnavailable(GimbalError):
    """The serial port could not be opened (wrong name, unplugged, in use).
    ``reason`` is what the port said, ``errno`` the operating system's code where it gave one."""

    def __init__(self, port: str, error: Exception):
        self.port, self.errno, self.reason = port, getattr(error, "errno", None), str(error)
        super().__init__(
            f"cannot open the gimbal port {port!r}: {error}. List the boards with "
            f"`ls /dev/serial/by-id/` (or /dev/ttyACM*, /dev/ttyUSB*), set gimbal.port in the "
            f"site file, and close any other program using the port (e.g. a serial monitor)."
        )


class LinkLost(GimbalError):
    """The serial link failed: an I/O error, no reply in time, or a board reset."""


def available_ports() -> list[str]:
    return sorted(p.device for p in serial.tools.list_ports.comports())


class SerialLink:
    """One open serial port: writes, and lines read before a deadline. Serial
    failures become LinkLost, so a driver can tell a lost port from a fault.

    Opening the port asserts DTR, which resets an Uno. A line longer than
    ``max_line_bytes`` (if given) is handed on cut at that length.
    """

    def __init__(self, port: str, baud: int, *, write_timeout: float = 1.0, max_line_bytes: int | None = None):
        self.port = port
        self.max_line_bytes = max_line_bytes
        try:
            self._serial = serial.Serial(port, baud, timeout=READ_SLICE_S, write_timeout=write_timeout)
        except (serial.SerialException, OSError, ValueError) as error:
            raise PortUnavailable(port, error) from error
        self._buffer = bytearray()
        self.received: list[str] = []  # everything read so far, for error messages

    def write(self, data: bytes) -> None:
        try:
            self._serial.write(data)
            self._serial.flush()
        except (serial.SerialException, OSError) as error:
            raise LinkLost(f"writing to {self.port} failed: {error}") from error

    def read_line(self, deadline: float) -> str | None:
        """The next whole line (without CR/LF), or None once ``deadline`` passes;
        bytes of a line not yet ended stay for the next call."""
        while (line := self._take_line()) is None:
            if time.monotonic() >= deadline:
                return None
            try:
                self._buffer += self._serial.read(max(1, self._serial.in_waiting))
            except (serial.SerialException, OSError) as error:
                raise LinkLost(f"reading from {self.port} failed: {error}") from error
        self.received.append(line)
        return line

    def _take_line(self) -> str | None:
        newline = self._buffer.find(b"\n")
        if newline < 0 and self.max_line_bytes is not None and len(self._buffer) >= self.max_line_bytes:
            newline = self.max_line_bytes - 1  # too long for the protocol: hand it on as it is
        if newline < 0:
            return None
        raw = bytes(self._buffer[: newline + 1])
        del self._buffer[: newline + 1]
        return raw.decode("latin-1").strip("\r\n\x00 \t")

    def unread_text(self) -> str:
        return self._buffer.decode("latin-1")

    def close(self) -> None:
        try:
            self._serial.close()
        except (serial.SerialException, OSError):
            pass  # the port is already gone; nothing left to release
