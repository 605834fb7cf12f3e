"""Gimbal backend for the project's own Arduino sketch (``firmware/gimbal/gimbal.ino``).

The sketch speaks a line protocol over USB serial (documented in
``firmware/README.md``): one command line, one reply line, ``ok ...`` or
``err <code> <text>``.  Positions are whole motor steps; this driver converts
degrees with :class:`rig.gimbals.base.StepSize`, sends the site's soft limits and
motion settings on every connection, and polls ``S`` until a move is done.

Opening the port resets an Uno (DTR), so every connection starts by waiting
for the banner ``selfcam-gimbal <version> position=<restored|power-on>``.  The
sketch keeps its position in EEPROM between moves, which is what lets this
driver recover a lost link: it reconnects, re-reads the position and retries
the command, unless the board came back without its position (it was reset in
mid-move), which is reported as an error with the motors stopped. A port that
does not come back within ``reconnect_timeout`` raises GimbalGone, and the
next command tries to reconnect once more.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from rig.gimbals.base import Gimbal, GimbalError, GimbalGone, GimbalLimits, LimitError, StepSize
from rig.gimbals.serial_link import LinkLost, PortUnavailable, SerialLink

BANNER_PREFIX = "selfcam-gimbal "
SUPPORTED_MAJOR = 1
MAX_REPLY_BYTES = 256
MAX_JUNK_LINES = 3  # lines other than the banner before a device is judged not to be the sketch
SPEED_RANGE = (1, 4000)  # steps/s, as firmware/gimbal/gimbal.ino accepts
ACCEL_RANGE = (1, 100000)  # steps/s²
FLASH_HINT = "flash firmware/gimbal/gimbal.ino onto the Uno (make -C firmware flash PORT={port})"

# What the sketch's error codes mean for whoever reads the message.
ERROR_HINTS = {
    1: "the firmware does not know this command: it is older than this driver; " + FLASH_HINT,
    2: "the firmware could not parse the line: a driver bug, please report it",
    3: "outside the firmware's limits; nothing was moved",
    4: "the gimbal is still moving; wait until it is done",
    5: "the line is longer than the firmware accepts: a driver bug, please report it",
}


class SketchError(GimbalError):
    """The sketch answered ``err <code> <text>``."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class MotionProfile:
    """Top speed (steps/s) and acceleration (steps/s²) of each axis, as the sketch applies them."""

    pan_speed: int = 800
    tilt_speed: int = 800
    pan_accel: int = 1600
    tilt_accel: int = 1600

    def __post_init__(self) -> None:
        for name, (low, high) in (
            ("pan_speed", SPEED_RANGE),
            ("tilt_speed", SPEED_RANGE),
            ("pan_accel", ACCEL_RANGE),
            ("tilt_accel", ACCEL_RANGE),
        ):
            value = getattr(self, name)
            if not (isinstance(value, int) and low <= value <= high):
                raise ValueError(f"{name} = {value!r}: the sketch accepts whole numbers from {low} to {high}")

    def move_seconds(self, pan_steps: int, tilt_steps: int) -> float:
        """Duration of a move from rest to rest: the slower axis of two trapezoids."""
        return max(
            _trapezoid_seconds(abs(pan_steps), self.pan_speed, self.pan_accel),
            _trapezoid_seconds(abs(tilt_steps), self.tilt_speed, self.tilt_accel),
        )


def _trapezoid_seconds(distance: int, speed: float, accel: float) -> float:
    if distance * accel >= speed * speed:  # reaches top speed
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


class SketchLink:
    """One open connection to the sketch: handshake on open, then request/reply.

    The host sends a line only after the previous reply came, so at most one
    short line sits in the Uno's 64-byte receive buffer.
    """

    def __init__(self, port: str, baud: int = 115200, *, banner_timeout: float = 3.0, reply_timeout: float = 1.0):
        self.port = port
        self.reply_timeout = reply_timeout
        self._line = SerialLink(port, baud, max_line_bytes=MAX_REPLY_BYTES)
        try:
            self.banner = self._handshake(banner_timeout)
        except BaseException:
            self._line.close()
            raise
        self.version = self.banner.split()[1]
        self.position_restored = "position=restored" in self.banner.split()

    def request(self, line: str) -> str:
        """Send one command; return the reply after ``ok`` or raise SketchError/LinkLost."""
        try:
            self._line.write(line.encode("ascii") + b"\n")
            reply = self._line.read_line(time.monotonic() + self.reply_timeout)
        except LinkLost as lost:
            raise LinkLost(f"{self.port}: serial link failed during {line!r}: {lost}") from lost
        if reply is None:
            raise LinkLost(f"{self.port}: no reply to {line!r} within {self.reply_timeout:.1f} s")
        return self._parse_reply(line, reply)

    def close(self) -> None:
        self._line.close()

    def _parse_reply(self, line: str, reply: str) -> str:
        if reply == "ok" or reply.startswith("ok "):
            return reply[3:]
        if reply.startswith("err "):
            raise self._error(line, reply)
        if reply.startswith(BANNER_PREFIX):
            raise LinkLost(
                f"{self.port}: the board reset by itself (banner {reply!r} instead of a "
                f"reply to {line!r}): check the motor power supply for brown-outs"
            )
        raise GimbalError(f"{self.port}: unexpected reply {reply!r} to {line!r}; is another program using the port?")

    def _error(self, line: str, reply: str) -> SketchError:
        parts = reply.split(maxsplit=2)
        code = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else 0
        text = parts[2] if len(parts) > 2 else ""
        hint = ERROR_HINTS.get(code, "unknown error code").format(port=self.port)
        message = f"{self.port}: the gimbal sketch refused {line!r}: {text} ({hint})"
        return LimitError(message) if code == 3 else SketchError(message, code)

    def _handshake(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        received = []
        while len(received) < MAX_JUNK_LINES and (line := self._line.read_line(deadline)) is not None:
            # Noise on the line at reset may precede the banner on the same line.
            if BANNER_PREFIX in line:
                return self._checked_banner(line[line.index(BANNER_PREFIX) :])
            if line:
                received.append(line)
        return self._checked_banner(self._ask_for_identity(timeout, received))

    def _ask_for_identity(self, waited: float, received: list[str]) -> str:
        """No banner: the board may not reset on open (no DTR); ask it who it
        is. What it said so far may be the tail of a banner printed while the
        port opened, cut by the open's input flush (a board without DTR reset
        that has just powered up says "power-on"), so only an answer that is
        not the banner makes it "not the sketch"."""
        try:
            reply = self.request("I")
        except LinkLost:
            reply = None
        except GimbalError as exc:
            raise GimbalError(_not_a_sketch_message(self.port, received + [str(exc)])) from exc
        if reply is not None and reply.startswith(BANNER_PREFIX):
            return reply
        if received or reply is not None:
            raise GimbalError(_not_a_sketch_message(self.port, received + ([reply] if reply else [])))
        raise GimbalError(
            f"{self.port}: no banner from the gimbal within {waited:.1f} s and no answer to 'I'. "
            f"The board is not running the selfcam sketch, is still starting, or hangs: press "
            f"the Uno's reset button and retry, raise banner_timeout, or " + FLASH_HINT.format(port=self.port) + "."
        )

    def _checked_banner(self, banner: str) -> str:
        fields = banner.split()
        major = fields[1].split(".")[0] if len(fields) > 1 else ""
        if major != str(SUPPORTED_MAJOR):
            raise GimbalError(
                f"{self.port}: firmware {banner!r} is not supported by this driver "
                f"(needs {BANNER_PREFIX}{SUPPORTED_MAJOR}.x): "
                + FLASH_HINT.format(port=self.port)
                + " from this checkout"
            )
        return banner


def _not_a_sketch_message(port: str, received: list[str]) -> str:
    sample = " | ".join(dict.fromkeys(received))[:120]  # each distinct line once
    grbl = ' It runs GRBL: set gimbal.backend = "grbl".' if "grbl" in sample.lower() else ""
    return (
        f"{port}: this is not a selfcam gimbal sketch: it said {sample!r} instead of the banner "
        f"'{BANNER_PREFIX}{SUPPORTED_MAJOR}.x'.{grbl} Check that the port is the gimbal's "
        f"Uno, or " + FLASH_HINT.format(port=port) + "."
    )


class SketchGimbal(Gimbal):
    """The pan-tilt head driven by ``firmware/gimbal/gimbal.ino``.

    ``move_to`` returns once both motors stopped.  A lost link (cable pulled,
    board hung) is recovered once per command by reopening the port within
    ``reconnect_timeout``; a failure leaves the motors stopped.
    """

    def __init__(
        self,
        port: str,
        limits: GimbalLimits = GimbalLimits(),
        steps: StepSize = StepSize(),
        baud: int = 115200,
        *,
        profile: MotionProfile = MotionProfile(),
        banner_timeout: float = 3.0,
        reply_timeout: float = 1.0,
        reconnect_timeout: float = 5.0,
        poll_interval: float = 0.02,
    ):
        super().__init__(limits, steps)
        self.port, self.baud, self.profile = port, baud, profile
        self.banner_timeout, self.reply_timeout = banner_timeout, reply_timeout
        self.reconnect_timeout, self.poll_interval = reconnect_timeout, poll_interval
        self._moving = False
        self._last_steps = (0, 0)
        self._target_steps = (0, 0)
        self._lost = False  # the link went and reconnecting failed: the next command tries again
        self.lamp_on = False  # what the lamp output should be; a board reset switches it off
        self._link: SketchLink | None = self._connect()

    # -- Gimbal interface ------------------------------------------------------

    def _move_to(self, pan: float, tilt: float) -> None:
        target = self._to_steps(pan, tilt)
        self._request(f"M {target[0]} {target[1]}")
        self._moving = True
        self._target_steps = target

    def wait_until_idle(self, timeout: float | None = None) -> None:
        if timeout is None:
            timeout = self._expected_move_seconds() * 2.0 + 2.0
        deadline = time.monotonic() + timeout
        while self._status() == "busy":
            if time.monotonic() > deadline:
                self._halt(self._connected_link())
                raise GimbalError(
                    f"{self.port}: the gimbal did not finish its move within {timeout:.1f} s; it was "
                    f"told to stop and came to rest at pan {self._last_steps[0]}, tilt "
                    f"{self._last_steps[1]} steps. Check the motion settings and the motor power supply."
                )
            time.sleep(self.poll_interval)
        self._moving = False

    def position(self) -> tuple[float, float]:
        pan_steps, tilt_steps = self._read_steps("P", self._request("P").split())
        return pan_steps * self.steps.pan, tilt_steps * self.steps.tilt

    def describe(self) -> dict[str, object]:
        state = self._status()
        link = self._connected_link()
        info = super().describe()
        info.update(
            port=self.port,
            firmware=link.version,
            state=state,
            position_source="restored" if link.position_restored else "power-on",
        )
        return info

    def close(self) -> None:
        """Stop any motion, then release the port."""
        self._lost = False  # closed on purpose: nothing to reconnect
        if self._link is None:
            return
        try:
            if self._moving:
                self._halt(self._link)
        finally:
            self._link.close()
            self._link = None

    # -- extras of this backend ------------------------------------------------

    def stop(self) -> None:
        """Decelerate both motors to rest now (they keep their position)."""
        self._halt(self._connected_link())

    def switch_lamp(self, on: bool) -> None:
        """The lamp output (the shield's CoolEn pin, A3): ``O 1`` on, ``O 0`` off."""
        self.lamp_on = on
        self._request(f"O {int(on)}")

    def zero(self) -> None:
        """Declare the current physical position to be pan 0°, tilt 0° (the sketch saves it)."""
        self._request("Z")
        self._last_steps = self._target_steps = (0, 0)

    # -- steps and limits ------------------------------------------------------

    def _to_steps(self, pan: float, tilt: float) -> tuple[int, int]:
        """Nearest whole steps, kept inside the limits (rounding may cross them by half a step)."""
        (pan_lo, pan_hi), (tilt_lo, tilt_hi) = self._limit_steps()
        pan_steps = min(max(round(pan / self.steps.pan), pan_lo), pan_hi)
        tilt_steps = min(max(round(tilt / self.steps.tilt), tilt_lo), tilt_hi)
        return pan_steps, tilt_steps

    def _limit_steps(self) -> tuple[tuple[int, int], tuple[int, int]]:
        lim, eps = self.limits, 1e-9
        return (
            (math.ceil(lim.pan_min / self.steps.pan - eps), math.floor(lim.pan_max / self.steps.pan + eps)),
            (math.ceil(lim.tilt_min / self.steps.tilt - eps), math.floor(lim.tilt_max / self.steps.tilt + eps)),
        )

    def _expected_move_seconds(self) -> float:
        return self.profile.move_seconds(
            self._target_steps[0] - self._last_steps[0], self._target_steps[1] - self._last_steps[1]
        )

    # -- replies ---------------------------------------------------------------

    def _status(self) -> str:
        return self._read_status(self._request("S"))

    def _read_status(self, reply: str) -> str:
        """``busy|done <pan> <tilt>``: remember the position, return the state."""
        fields = reply.split()
        if len(fields) != 3 or fields[0] not in ("busy", "done"):
            raise GimbalError(f"{self.port}: malformed status reply {reply!r}")
        self._read_steps("S", fields[1:])
        return fields[0]

    def _read_steps(self, command: str, fields: list[str]) -> tuple[int, int]:
        try:
            pan_steps, tilt_steps = (int(f) for f in fields)
        except ValueError:
            raise GimbalError(f"{self.port}: malformed reply {' '.join(fields)!r} to {command!r}") from None
        self._last_steps = (pan_steps, tilt_steps)
        return self._last_steps

    # -- the link --------------------------------------------------------------

    def _connected_link(self) -> SketchLink:
        if self._link is None and self._lost:
            raise LinkLost(f"{self.port}: the link was lost earlier and reconnecting failed")
        if self._link is None:
            raise GimbalError(f"{self.port}: the gimbal is closed; open a new SketchGimbal")
        return self._link

    def _request(self, line: str) -> str:
        try:
            return self._connected_link().request(line)
        except LinkLost as lost:
            self._reconnect(lost)
            return self._connected_link().request(line)  # every command is absolute: a retry is safe

    def _halt(self, link: SketchLink) -> None:
        """Tell the sketch to stop and wait (bounded) until the motors are at rest."""
        link.request("X")
        p = self.profile
        deadline = time.monotonic() + 2.0 + max(p.pan_speed / p.pan_accel, p.tilt_speed / p.tilt_accel)
        while self._read_status(link.request("S")) == "busy" and time.monotonic() < deadline:
            time.sleep(self.poll_interval)
        self._moving = False

    def _connect(self) -> SketchLink:
        link = SketchLink(self.port, self.baud, banner_timeout=self.banner_timeout, reply_timeout=self.reply_timeout)
        try:
            self._configure(link)
        except BaseException:
            link.close()
            raise
        return link

    def _configure(self, link: SketchLink) -> None:
        """Bring a fresh connection to a known state: at rest, with the site's limits and motion."""
        if not link.position_restored and (self._moving or self._last_steps != (0, 0)):
            raise GimbalError(
                f"{self.port}: the gimbal came back without its position (it was reset while "
                f"{'moving' if self._moving else 'away from zero'}); its motors are stopped. Centre it "
                f"by hand and call zero(), then run again."
            )
        if self._read_status(link.request("S")) == "busy":  # a board that did not reset on open
            self._halt(link)
        (pan_lo, pan_hi), (tilt_lo, tilt_hi) = self._limit_steps()
        p = self.profile
        lamp = ["O 1"] if self.lamp_on else []  # back on after the reset that reconnecting brings
        for line in (
            f"L {pan_lo} {pan_hi} {tilt_lo} {tilt_hi}",
            f"V {p.pan_speed} {p.tilt_speed}",
            f"A {p.pan_accel} {p.tilt_accel}",
            *lamp,
        ):
            try:
                link.request(line)
            except (SketchError, LimitError) as exc:
                raise GimbalError(f"{exc} — check the gimbal limits and motion settings of the site") from exc

    def _reconnect(self, lost: LinkLost) -> None:
        if self._link is not None:
            self._link.close()
        self._link, self._lost = None, True
        deadline = time.monotonic() + self.reconnect_timeout
        while True:
            time.sleep(0.2)  # let the board re-enumerate; also a clean close-open for its DTR reset
            try:
                self._link = self._connect()
                self._lost = self._moving = False  # the reset stopped the motors
                return
            except PortUnavailable as exc:
                if time.monotonic() > deadline:
                    raise GimbalGone(
                        f"{lost} — the port did not come back within {self.reconnect_timeout:g} s: {exc}"
                    ) from exc
            except GimbalError as exc:
                raise GimbalError(f"{lost} — reconnecting failed: {exc}") from exc
