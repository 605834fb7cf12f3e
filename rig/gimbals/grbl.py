"""The gimbal on GRBL 1.1 (Arduino Uno + CNC Shield V3), over USB serial.

GRBL is a CNC firmware, so the driver makes one "mm" one degree: ``$100`` and
``$101`` (steps per unit) are set from the rig's step sizes, X is pan and Y is
tilt, and every move is ``G1 X<pan> Y<tilt> F<deg/min>`` in absolute work
coordinates. What the protocol asks of a host, and how this driver does it:

* opening the port resets the Uno (DTR) and GRBL prints ``Grbl 1.1x ['$' for
  help]``, but a board without DTR reset keeps running and says nothing: the
  driver asks ``?`` at once (and again while a reset board boots), takes the
  version from the banner or from ``$I``, and sends a soft reset (0x18) only
  when neither answers;
* lines are streamed by character counting, never more than GRBL's 128-byte RX
  buffer holds (bytes beyond it are silently dropped); EEPROM writes
  (``$N=value``, ``G10``) are sent one at a time, as GRBL's docs ask;
* ``ok`` / ``error:N`` answer each line, ``ALARM:N`` can come at any time:
  both become exceptions carrying GRBL's own meaning of the code;
* a move is over when the real-time ``?`` report (polled at 5 Hz at most)
  says ``Idle`` at the target;
* on any failure the head is stopped: feed hold, then a soft reset once the
  hold is complete, which keeps GRBL's position (a reset in motion would not);
  a line GRBL does not answer gets the same, and GRBL's RX buffer is then empty,
  so nothing more is streamed into a board that stopped reading;
* after ``ALARM:N`` GRBL waits about 500 ms and, for a hard or soft limit,
  throws away any reset sent in that time before it prints ``[MSG:Reset to
  continue]``: the driver resets after that message, and sends the reset again
  until the banner comes;
* an unanswered ``?`` (GRBL loses one now and then) is asked again;
* every read has a timeout; a lost port (USB unplugged) is reopened and the
  position re-synced from a status report before the move is sent again; a port
  that does not come back within ``reconnect_timeout`` raises GimbalGone, and
  the next command tries to reconnect once more.

The settings a user flashes by hand, wiring and homing: ``docs/grbl.md``.
What GRBL's codes mean is in ``grbl_codes``, its ``$`` settings in
``grbl_settings``, its status report in ``grbl_status``. ``GrblGimbal`` stays
whole here, over 500 lines, because connecting, streaming, alarms and recovery
are one state machine over the same link, answer queue and last known pose:
spread over modules, that state would be reached into from outside.
"""

from __future__ import annotations

import errno
import logging
import math
import re
import time
from collections import deque
from collections.abc import Iterable, Mapping

from rig.gimbals.base import Gimbal, GimbalError, GimbalGone, GimbalLimits, StepSize
from rig.gimbals.grbl_codes import HOMING_FAILURES, POSITION_LOST, GrblAlarm, GrblError, GrblSoftLimit
from rig.gimbals.grbl_settings import Disagreement, check_parameters, settings_disagreements
from rig.gimbals.grbl_status import GrblStatus, parse_status
from rig.gimbals.serial_link import LinkLost, PortUnavailable, SerialLink, available_ports
from rig.gimbals.sketch import BANNER_PREFIX as SKETCH_BANNER_PREFIX
from validation.problems import BadInput, Problem

log = logging.getLogger(__name__)

GRBL_BAUD = 115200
RX_BUFFER_BYTES = 128  # GRBL 1.1 on an ATmega328P (RX_BUFFER_SIZE)
MIN_STATUS_INTERVAL_S = 0.2  # GRBL's docs: status reports at no more than 5 Hz
SOFT_RESET = b"\x18"
FEED_HOLD = b"!"
STATUS_QUERY = b"?"

RESET_RETRY_S = 1.0  # a reset unanswered this long is sent again: GRBL loses one inside its 500 ms alarm delay
STATUS_REASK_S = 0.5  # a '?' unanswered this long was lost: ask again (still under GRBL's 5 Hz)
CONNECT_PROBE_S = 0.25  # while a board reset by the open boots, its bootloader swallows '?': ask again
CRITICAL_ALARMS = frozenset({1, 2})  # hard and soft limits: only a reset after "Reset to continue" gets out
RESET_TO_CONTINUE = "[MSG:Reset to continue]"
BUSY_STATES = frozenset({"Run", "Hold", "Jog", "Home", "Door"})

BANNER_RE = re.compile(r"Grbl (\d+\.\d+)(\w*) \['\$' for help\]")
VERSION_RE = re.compile(r"^\[VER:(\d+\.\d+)(\w*)\.")
ERROR_RE = re.compile(r"^error:(\d+)$")
ALARM_RE = re.compile(r"^ALARM:(\d+)$")
SETTING_RE = re.compile(r"^\$(\d+)=(-?[\d.]+)")


def _port_problem(port: str, message: str) -> BadInput:
    return BadInput([Problem("gimbal", message, key="port", value=port)])


class GrblGimbal(Gimbal):
    """A pan-tilt head driven by GRBL 1.1: X is pan, Y is tilt, one "mm" one degree.

    Connects in the constructor. ``homing=True`` runs GRBL's ``$H`` whenever GRBL
    is locked in alarm (always after power-up when ``$22=1``) and then declares
    the head to be at ``homed_position`` (pan, tilt in degrees). Without homing
    an alarm is unlocked with ``$X``. ``settings`` are extra GRBL settings the
    driver makes sure of at connect (written only where they differ), e.g.
    ``{110: 1800, 111: 1200, 120: 60, 121: 40}``; ``$100``/``$101`` always follow
    ``steps``.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = GRBL_BAUD,
        limits: GimbalLimits = GimbalLimits(),
        steps: StepSize = StepSize(),
        feed_rate: float = 1200.0,
        settings: Mapping[int, float] | None = None,
        homing: bool = False,
        homed_position: tuple[float, float] | None = None,
        banner_timeout: float = 3.0,
        command_timeout: float = 5.0,
        move_timeout: float = 60.0,
        homing_timeout: float = 120.0,
        reconnect_timeout: float = 20.0,
        status_interval: float = MIN_STATUS_INTERVAL_S,
    ):
        super().__init__(limits, steps)
        check_parameters(port, baud, feed_rate, status_interval, homed_position, settings or {}, steps)
        self.port, self.baud, self.feed_rate = port, baud, float(feed_rate)
        self.extra_settings = dict(settings or {})
        self.homing, self.homed_position = homing, homed_position
        self.banner_timeout, self.command_timeout = banner_timeout, command_timeout
        self.move_timeout, self.homing_timeout = move_timeout, homing_timeout
        self.reconnect_timeout, self.status_interval = reconnect_timeout, status_interval
        self.version: str | None = None
        self.grbl_settings: dict[int, float] = {}
        self.messages: deque[str] = deque(maxlen=50)  # GRBL's [MSG:...] feedback, newest last
        self._link: SerialLink | None = None
        self._responses: deque[str] = deque()
        self._feedback: list[str] = []  # non-report lines that came with the current command's answer
        self._synced = False  # False while (re)connecting: reports must not overwrite the last known pose
        self._wco: tuple[float, ...] | None = None
        self._status: GrblStatus | None = None
        self._status_is_current = False  # no command sent since the last Idle report
        self._last_query = -math.inf
        self._target: tuple[float, float] | None = None
        self._last_known: tuple[float, float] | None = None
        self._idle_not_at_target = 0
        self._recovering = False
        self._needs_reset = False  # a recovery failed: reset and re-sync before anything else is sent
        self.lamp_on = False  # what the flood coolant output (the lamp, where one is wired to it) should be
        self._connect(first=True)

    # -- the Gimbal interface ----------------------------------------------------------

    def move_to(self, pan: float, tilt: float) -> tuple[float, float]:
        self.limits.check(pan, tilt)  # refuse before anything reaches the port
        return self._with_reconnect(lambda: super(GrblGimbal, self).move_to(pan, tilt))

    def _move_to(self, pan: float, tilt: float) -> None:
        self._target = (pan, tilt)
        self.stream([f"G1 X{pan:.3f} Y{tilt:.3f} F{self.feed_rate:.1f}"], timeout=self.move_timeout)

    def wait_until_idle(self, timeout: float | None = None) -> None:
        timeout = self.move_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        target = self._target
        self._idle_not_at_target = 0
        while True:
            status = self._query_status()
            if status.state == "Alarm":
                self._recover(rehome=True)
                raise GimbalError(
                    f"GRBL went into alarm while moving to {target} (messages: "
                    f"{list(self.messages)[-3:]}); it has been reset and unlocked or re-homed"
                )
            if status.state == "Idle" and self._at_target(status):
                self._target = None
                return
            self._count_idle_elsewhere(status)
            if time.monotonic() >= deadline:
                self._make_safe()
                raise GimbalError(
                    f"the gimbal did not reach {target} within {timeout:g} s (GRBL last said {status.state} "
                    f"at {self._work_position(status)}); it has been stopped with a feed hold and a soft "
                    "reset. Check that the motors are powered and free to turn, or raise move_timeout."
                )

    def _count_idle_elsewhere(self, status: GrblStatus) -> None:
        # Right after "ok" GRBL may still say Idle before its cycle starts; three such
        # reports in a row mean the move was lost (e.g. a reset from the front panel).
        self._idle_not_at_target = self._idle_not_at_target + 1 if status.state == "Idle" else 0
        if self._idle_not_at_target >= 3:
            self._idle_not_at_target = 0
            raise GimbalError(
                f"GRBL is idle at {self._work_position(status)} but was sent to {self._target}: "
                "the move was dropped (was the board reset?)"
            )

    def position(self) -> tuple[float, float]:
        return self._with_reconnect(self._current_position)

    def describe(self) -> dict[str, object]:
        status = self._with_reconnect(self._query_status)
        pan, tilt = self._work_position(status)
        return {
            "backend": type(self).__name__,
            "port": self.port,
            "firmware": f"Grbl {self.version}",
            "state": status.state,
            "pan": pan,
            "tilt": tilt,
            "homing": self.homing,
            "settings": {f"${k}": v for k, v in sorted(self.grbl_settings.items()) if k >= 100},
        }

    def close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None

    # -- public GRBL operations ----------------------------------------------------------

    def stream(self, lines: Iterable[str], timeout: float | None = None) -> None:
        """Send G-code lines by character counting: the bytes not yet answered never
        exceed GRBL's RX buffer. On ``error:N`` the head is stopped and GrblError raised."""
        self._send(lines, window=RX_BUFFER_BYTES - 1, timeout=timeout)

    def status(self) -> GrblStatus:
        return self._query_status()

    def switch_lamp(self, on: bool) -> None:
        """The flood coolant output (CoolEn, A3 on the CNC Shield): M8 on, M9 off.
        GRBL sets it once the moves before it have finished."""
        self.lamp_on = on
        self._with_reconnect(lambda: self._send_one("M8" if on else "M9"))

    def declare_position(self, pan: float, tilt: float) -> None:
        """Make GRBL report the head's current pose as (pan, tilt): sets the G54
        offset (``G10 L20 P1``), which GRBL keeps in EEPROM."""
        self._send_one(f"G10 L20 P1 X{pan:.3f} Y{tilt:.3f}")
        self._last_known = (pan, tilt)

    def check_settings(self) -> list[Disagreement]:
        """Read ``$$`` and the work offset afresh and compare GRBL's step, travel,
        soft-limit and homing settings with the limits and steps this driver was given."""
        self.grbl_settings = self._with_reconnect(self._read_settings)
        self._with_reconnect(self._query_status)
        return settings_disagreements(
            self.grbl_settings, self.limits, self.steps, self.homing, self._wco or (0.0, 0.0, 0.0)
        )

    def run_homing_cycle(self) -> None:
        """GRBL's ``$H``; afterwards the pose is ``homed_position`` if configured."""
        self._synced = False
        self._send_one("$H", timeout=self.homing_timeout)
        if self.homed_position is not None:
            self.declare_position(*self.homed_position)
        self._resync_position(trust_grbl=True)

    # -- connecting ------------------------------------------------------------------------

    def _connect(self, first: bool) -> None:
        self._synced = False
        self._link = self._open_link(first)
        self._responses.clear()
        self._wco, self._status = None, None
        try:
            self.version = self._await_version(first)
            self.grbl_settings = self._read_settings()
            self._check_homing_enabled()
            self._ensure_settings()
            self._set_up_after_reset()
        except BaseException:
            self.close()
            raise

    def _set_up_after_reset(self, rehome: bool = True, trust_grbl: bool = False) -> None:
        homed = self._leave_alarm(self._query_status(), rehome)
        self.stream(["G21 G90 G54 G94"])  # mm (= degrees), absolute, work coordinates, units per minute
        if self.lamp_on:
            self.stream(["M8"])  # every reset and alarm switches the coolant output off: the lamp comes back on
        if not homed:
            self._resync_position(trust_grbl)

    def _open_link(self, first: bool) -> SerialLink:
        try:
            return SerialLink(self.port, self.baud, write_timeout=self.command_timeout)
        except PortUnavailable as error:
            if not first:
                raise LinkLost(f"cannot reopen {self.port}: {error.reason}") from error
            raise self._open_problem(error) from error

    def _open_problem(self, error: PortUnavailable) -> BadInput:
        ports = ", ".join(available_ports()) or "none found"
        if error.errno == errno.ENOENT:
            return _port_problem(
                self.port,
                f"no such serial port; ports on this computer: {ports}. "
                "Plug the gimbal in, or set port to the one that appears when you do",
            )
        if error.errno == errno.EACCES:
            return _port_problem(
                self.port,
                "permission denied: add your user to the 'dialout' group "
                "(sudo usermod -aG dialout $USER, then log in again)",
            )
        return _port_problem(self.port, f"cannot open the port ({error.reason}); ports on this computer: {ports}")

    def _await_version(self, first: bool) -> str:
        """Ask first; reset only a board that neither printed its banner nor answered."""
        version = self._probe() or self._reset_until_banner(self.banner_timeout)
        if version is None:
            raise self._no_banner_error(first)
        if not version.startswith("1.1"):
            raise _port_problem(
                self.port,
                f"found Grbl {version}; this driver speaks GRBL 1.1's protocol: flash GRBL 1.1h (docs/grbl.md)",
            )
        return version

    def _probe(self) -> str | None:
        """The version of a GRBL that talks without a reset: the banner of a board
        the open reset (its bootloader swallows '?', so it is asked again while
        it boots), or ``$I`` from one that kept running and answered '?'. A head
        still moving from an earlier session is held first; None: reset it."""
        deadline = time.monotonic() + self.banner_timeout
        while time.monotonic() < deadline:
            self._io().write(STATUS_QUERY)
            asked_until = min(deadline, time.monotonic() + CONNECT_PROBE_S)
            while (line := self._io().read_line(asked_until)) is not None:
                if match := BANNER_RE.search(line):
                    return match.group(1) + match.group(2)
                if line.startswith("<"):
                    return self._running_version(line)
        return None

    def _running_version(self, report: str) -> str | None:
        try:
            status = parse_status(report)
        except ValueError:
            return None  # not GRBL 1.1's report: the banner after a reset will say what it is
        if status.state in BUSY_STATES:
            self._io().write(FEED_HOLD)  # a reset in motion would lose the position
            self._await_hold_complete(time.monotonic() + self.command_timeout)
            return None
        return self._build_info_version()

    def _build_info_version(self) -> str | None:
        """``$I``: ``[VER:1.1h.20190830:]``, ``[OPT:...]``, ``ok``; read up to that
        ``ok`` so no answer is left over for the next command."""
        self._io().write(b"\n$I\n")  # the newline first ends anything an earlier session left half-sent
        deadline = time.monotonic() + self.command_timeout
        version = None
        while (line := self._io().read_line(deadline)) is not None:
            if match := VERSION_RE.match(line):
                version = match.group(1) + match.group(2)
            elif line == "ok" and version is not None:
                return version
        return None

    def _reset_until_banner(self, timeout: float) -> str | None:
        """Soft reset, sent again every RESET_RETRY_S until the banner comes
        within ``timeout``: GRBL throws away a reset that lands in an alarm's delay."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            self._io().write(SOFT_RESET)
            if (version := self._await_banner(min(RESET_RETRY_S, left))) is not None:
                return version
        return None

    def _await_banner(self, timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        while (line := self._io().read_line(deadline)) is not None:
            if match := BANNER_RE.search(line):
                return match.group(1) + match.group(2)
        return None

    def _no_banner_error(self, first: bool) -> GimbalError | BadInput:
        heard = " | ".join(self._io().received + [self._io().unread_text()]).strip(" |")
        self.close()
        wait = f"{2 * self.banner_timeout:.1f} s"
        if SKETCH_BANNER_PREFIX in heard:
            return _port_problem(
                self.port,
                f"answered {heard[:120]!r}: this board runs the project's own "
                'gimbal sketch, not GRBL: set gimbal.backend = "sketch"',
            )
        if heard:
            return _port_problem(
                self.port,
                f"answered {heard[:120]!r} instead of GRBL's banner "
                f"\"Grbl 1.1h ['$' for help]\": this is not GRBL 1.1 at {self.baud} baud. Check the "
                "port, that the baud rate is 115200, and that the board runs GRBL 1.1",
            )
        message = (
            f"no GRBL banner within {wait}, even after a soft reset: check that the board is powered "
            "and runs GRBL 1.1, and that this is its port"
        )
        if first:
            return _port_problem(self.port, message + f" (ports on this computer: {', '.join(available_ports())})")
        return GimbalError(f"{self.port}: {message}")

    def _read_settings(self) -> dict[int, float]:
        found: dict[int, float] = {}
        for line in self._send_one("$$"):  # "$0=10", "$1=25", ... then "ok"
            if match := SETTING_RE.match(line):
                found[int(match.group(1))] = float(match.group(2))
        return found

    def _check_homing_enabled(self) -> None:
        if self.homing and not self.grbl_settings.get(22) and not self.extra_settings.get(22):
            raise BadInput(
                [
                    Problem(
                        "gimbal",
                        "homing = true, but GRBL's homing is disabled ($22=0): wire the "
                        "limit switches and flash $22=1 (docs/grbl.md), or set homing = false",
                        key="homing",
                        value=True,
                    )
                ]
            )

    def _wanted_settings(self) -> dict[int, float]:
        return {**self.extra_settings, 100: 1.0 / self.steps.pan, 101: 1.0 / self.steps.tilt}

    def _ensure_settings(self) -> None:
        wanted = self._wanted_settings()
        # $20 (soft limits) is refused (error:10) until $22 (homing) is on, so it goes last.
        for key in sorted(wanted, key=lambda k: (k == 20, k)):
            if math.isclose(self.grbl_settings.get(key, math.nan), wanted[key], rel_tol=1e-3, abs_tol=1e-3):
                continue
            text = f"{wanted[key]:.0f}" if float(wanted[key]).is_integer() else f"{wanted[key]:.3f}"
            try:
                self._send_one(f"${key}={text}")  # an EEPROM write: one at a time, as GRBL asks
            except GrblError as error:
                raise BadInput(
                    [
                        Problem(
                            "gimbal",
                            f"GRBL refused it: {error.name}: {error.meaning}",
                            key=f"settings.${key}",
                            value=wanted[key],
                        )
                    ]
                ) from error
            self.grbl_settings[key] = float(text)
            log.info("GRBL setting $%d set to %s", key, text)

    def _leave_alarm(self, status: GrblStatus, rehome: bool) -> bool:
        """Home (if configured and the position may be lost) or unlock a GRBL locked
        in alarm; True if it homed."""
        if status.state != "Alarm":
            return False
        if self.homing and rehome:
            self.run_homing_cycle()
            return True
        log.warning("GRBL on %s was locked in alarm; unlocking with $X", self.port)
        self._send_one("$X")
        return False

    def _resync_position(self, trust_grbl: bool) -> None:
        """Take the pose from a status report. After a reconnect the board may have
        been reset (DTR, power loss) and count from zero: unless GRBL is to be
        trusted (it has just homed, or only had a soft reset), put the last known
        pose back."""
        reported = self._work_position(self._query_status())
        if not (trust_grbl or self._last_known is None or self._at(reported, self._last_known)):
            log.warning(
                "GRBL on %s reports %s after a reset; restoring the last known pose %s",
                self.port,
                reported,
                self._last_known,
            )
            self.declare_position(*self._last_known)
            reported = self._work_position(self._query_status())
        self._last_known = reported
        self._synced = True

    def _with_reconnect(self, operation):
        """Run ``operation``; if the port is lost (now, or by an earlier command),
        reconnect once and run it again. A board left unanswered by an earlier
        failure is reset and re-synced first."""
        try:
            if self._needs_reset:
                self._recover(rehome=True)
            return operation()
        except LinkLost as error:
            log.warning("lost the gimbal on %s (%s); reconnecting", self.port, error)
            self._reconnect(error)
            return operation()

    def _reconnect(self, cause: LinkLost) -> None:
        self.close()
        deadline = time.monotonic() + self.reconnect_timeout
        while True:
            try:
                self._connect(first=False)
                self._needs_reset = False  # connecting reset and re-synced it
                return
            except LinkLost:
                self.close()
                if time.monotonic() >= deadline:
                    raise GimbalGone(
                        f"lost the gimbal on {self.port} ({cause}) and it did not come back within "
                        f"{self.reconnect_timeout:.0f} s: check the USB cable and the board's power"
                    ) from cause
                time.sleep(0.1)

    def _io(self) -> SerialLink:
        """The open port; LinkLost where an earlier loss left none, so the caller reconnects."""
        if self._link is None:
            raise LinkLost(f"{self.port} is not open: it was lost earlier")
        return self._link

    # -- talking ---------------------------------------------------------------------------

    def _send(self, lines: Iterable[str], window: int, timeout: float | None) -> list[str]:
        """Send lines keeping at most ``window`` unanswered bytes in GRBL's buffer;
        return the feedback lines that came with the answers."""
        self._status_is_current = False
        self._feedback = []
        timeout = self.command_timeout if timeout is None else timeout
        in_flight: deque[tuple[str, int]] = deque()
        for line in lines:
            data = (line.strip() + "\n").encode("ascii")
            while in_flight and sum(n for _, n in in_flight) + len(data) > window:
                self._answer(in_flight.popleft()[0], timeout)
            self._io().write(data)
            in_flight.append((line, len(data)))
        while in_flight:
            self._answer(in_flight.popleft()[0], timeout)
        return self._feedback

    def _send_one(self, line: str, timeout: float | None = None) -> list[str]:
        return self._send([line], window=0, timeout=timeout)

    def _answer(self, line: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self._responses:
            if not self._pump(deadline):
                # The bytes still in GRBL's RX buffer are unaccounted for: stop, reset (which
                # empties the buffer) and re-sync before anything else is sent.
                self._make_safe()
                raise GimbalError(
                    f"GRBL on {self.port} did not answer {line!r} within {timeout:g} s; it has "
                    "been stopped with a feed hold, reset and re-synced. If this repeats, the board "
                    "may be hanging: power-cycle it"
                )
        answer = self._responses.popleft()
        if error := ERROR_RE.match(answer):
            self._make_safe()
            raise GrblError(int(error.group(1)), line)

    def _pump(self, deadline: float) -> bool:
        """Read one line and file it: answers queue up, reports update the status,
        an alarm or an unexpected reset raises. False if none came before ``deadline``."""
        line = self._io().read_line(deadline)
        if line is None:
            return False
        if line == "ok" or ERROR_RE.match(line):
            self._responses.append(line)
        elif line.startswith("<"):
            self._file_report(line)
        elif match := ALARM_RE.match(line):
            self._on_alarm(int(match.group(1)))
        elif BANNER_RE.search(line):
            raise LinkLost(f"GRBL on {self.port} reset itself unexpectedly")
        elif line:
            self._feedback.append(line)
            if line.startswith("[MSG:"):
                self.messages.append(line)
        return True

    def _on_alarm(self, code: int) -> None:
        """After ALARM:N GRBL either waits for a reset (limits) or resets itself
        and sits locked: reset it, then unlock or home as configured so the next
        move can run, and raise. A failed homing cycle is left locked."""
        context = f"while moving to {self._target}" if self._target else ""
        try:
            if code in CRITICAL_ALARMS:
                self._await_reset_to_continue()
            self._recover(rehome=code in POSITION_LOST, set_up=code not in HOMING_FAILURES)
        except GimbalError as error:
            log.error("GRBL on %s stays in alarm: %s", self.port, error)
        raise (GrblSoftLimit if code == 2 else GrblAlarm)(code, context)

    def _await_reset_to_continue(self) -> None:
        """A reset sent before this message is thrown away; if the message itself
        is lost, the reset is sent anyway, and again until the banner comes."""
        deadline = time.monotonic() + 2 * RESET_RETRY_S
        while (line := self._io().read_line(deadline)) is not None:
            if line == RESET_TO_CONTINUE:
                self.messages.append(line)
                return

    def _file_report(self, line: str) -> None:
        try:
            self._file_status(parse_status(line))
        except ValueError:  # a report garbled on the wire: the next '?' brings a whole one
            log.warning("GRBL on %s sent a garbled status report %r; ignored", self.port, line)

    def _file_status(self, status: GrblStatus) -> None:
        self._status = status
        if status.wco is not None:
            self._wco = status.wco
        if self._synced:
            self._last_known = self._work_position(status)

    def _query_status(self) -> GrblStatus:
        # Rate-limit to GRBL's recommended 5 Hz (or the configured interval).
        time.sleep(max(0.0, self._last_query + self.status_interval - time.monotonic()))
        self._last_query = time.monotonic()
        deadline = self._last_query + self.command_timeout
        self._status = None
        while self._status is None:
            if time.monotonic() >= deadline:
                self._needs_reset = True
                raise GimbalError(
                    f"GRBL on {self.port} answered none of the status queries ('?') sent over "
                    f"{self.command_timeout:g} s; the board may be hanging: power-cycle it"
                )
            self._io().write(STATUS_QUERY)  # again, if the last one was lost
            asked_until = min(deadline, time.monotonic() + STATUS_REASK_S)
            while self._status is None and self._pump(asked_until):
                pass
        self._status_is_current = self._status.state == "Idle"
        return self._status

    def _current_position(self) -> tuple[float, float]:
        status = self._status if self._status_is_current and self._status else self.status()
        return self._work_position(status)

    def _work_position(self, status: GrblStatus) -> tuple[float, float]:
        pan, tilt, *_ = status.work_position(self._wco)
        return pan, tilt

    def _at(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        # GRBL rounds targets to whole steps and reports three decimals.
        return abs(a[0] - b[0]) <= 0.5 * self.steps.pan + 2e-3 and abs(a[1] - b[1]) <= 0.5 * self.steps.tilt + 2e-3

    def _at_target(self, status: GrblStatus) -> bool:
        return self._target is None or self._at(self._work_position(status), self._target)

    # -- stopping safely -----------------------------------------------------------------

    def _make_safe(self) -> None:
        """Stop the head without losing position: feed hold, wait for the hold to
        complete, then soft reset (which clears the queue and any pending lines).
        A board that does not report the hold is reset all the same."""
        try:
            self._io().write(FEED_HOLD)
            self._await_hold_complete(time.monotonic() + self.command_timeout)
        except LinkLost as error:
            log.error("could not stop GRBL on %s: %s", self.port, error)
            return
        except GimbalError as error:
            log.warning("GRBL on %s did not report the feed hold (%s); resetting it anyway", self.port, error)
        try:
            self._recover(rehome=True)
        except GimbalError as error:  # includes a lost link: nothing more can be done from here
            log.error("could not stop GRBL on %s cleanly: %s", self.port, error)

    def _recover(self, rehome: bool, set_up: bool = True) -> None:
        """Soft reset; then leave any alarm (unlock, or home if ``rehome`` and
        configured), restore the modal state and take the pose from GRBL, whose
        step count a soft reset keeps. Not re-entered if setting up fails."""
        self._synced = False
        self._needs_reset = True  # until GRBL is back and set up
        self._soft_reset()
        if self._recovering:
            return  # the recovery this one interrupted sets GRBL up
        if set_up:
            self._recovering = True
            try:
                self._set_up_after_reset(rehome=rehome, trust_grbl=True)
            finally:
                self._recovering = False
        self._needs_reset = False

    def _await_hold_complete(self, deadline: float) -> None:
        while True:
            status = self._query_status()
            stopped = status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.substate == 0)
            if stopped or time.monotonic() >= deadline:
                return

    def _soft_reset(self) -> None:
        """Ctrl-X until the banner, then let the lines after it pass: GRBL may have
        reset itself as well (after some alarms), so a second banner can follow. A
        line that the reset aborted answers "ok" before the banner: skipped with
        everything else before it."""
        if self._reset_until_banner(self.command_timeout) is None:
            raise GimbalError(
                f"GRBL on {self.port} did not come back after a soft reset (sent every "
                f"{RESET_RETRY_S:g} s for {self.command_timeout:g} s): power-cycle the board"
            )
        deadline = time.monotonic() + self.command_timeout
        while time.monotonic() < deadline and (line := self._io().read_line(time.monotonic() + 0.05)) is not None:
            if line.startswith("[MSG:"):
                self.messages.append(line)
        self._responses.clear()
        self._target = None
