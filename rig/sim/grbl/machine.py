"""The emulated GRBL's machine state: the EEPROM ($ settings, G54-G59), the
boot, resets and alarms, the RX and line buffers, the main loop that executes
lines (G-code and $ commands) and the status reports.

``GrblMachine`` stands on the planner (``planner.py``) and under the pty
(``transport.py``), which gives it the emulated time (``_now``) and takes the
bytes it sends (``_emit``). It is one module, over 500 lines, because GRBL's
main loop, resets and alarms all act on the same state: the modal parser, the
pending wait and the alarm's delay.
"""

from __future__ import annotations

import abc
import math
import re
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from rig.sim.grbl.gcode import AXES, NUMBER_RE, GcodeBlock, GcodeError, parse_words
from rig.sim.grbl.planner import PLANNER_BLOCKS, Block, GrblPlanner, Hold

VERSION = "1.1h"
BUILD = "20190830"
RX_BUFFER_SIZE = 128
LINE_BUFFER_SIZE = 80
MAX_STEP_RATE_HZ = 30000
REPORT_WCO_REFRESH = {"busy": 30, "idle": 10}
REPORT_OVR_REFRESH = {"busy": 20, "idle": 10}

# GRBL 1.1's defaults.h (DEFAULTS_GENERIC); settings live in the emulated EEPROM.
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 0,
    21: 0,
    22: 0,
    23: 0,
    24: 25.0,
    25: 500.0,
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
    100: 250.0,
    101: 250.0,
    102: 250.0,
    110: 500.0,
    111: 500.0,
    112: 500.0,
    120: 10.0,
    121: 10.0,
    122: 10.0,
    130: 200.0,
    131: 200.0,
    132: 200.0,
}
INTEGER_SETTINGS = frozenset({0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32})
MOTION_NONE = 80  # G80: no motion mode
OVERFLOWED_LINE = "\0"  # what _take_line returns for a line longer than the line buffer
SETTING_WRITE_RE = re.compile(r"^\$(\d+)=(.*)$")


class GrblMachine(GrblPlanner):
    """GRBL 1.1h's firmware state. ``head`` is where the motors physically are
    (degrees with the driver's units), which GRBL's count follows until power is
    lost. ``limit_switches`` are the head positions where the X and Y switches
    close (on the homing side, positive unless ``$23`` inverts an axis); None: no switches."""

    def __init__(
        self,
        *,
        settings: dict[int, float] | None,
        boot_delay: float,
        alarm_delay: float,
        status_loss_every: int,
        head: tuple[float, float],
        limit_switches: tuple[float, float] | None,
    ):
        self.boot_delay = boot_delay
        self.alarm_delay = alarm_delay  # emulated seconds, like boot_delay
        self.status_loss_every = status_loss_every  # every Nth '?' goes unanswered; 0: none
        self.limit_switches = limit_switches
        # The EEPROM survives power cycles; everything else does not.
        self.settings = {**DEFAULT_SETTINGS, **(settings or {})}
        self.coordinate_systems = [[0.0, 0.0, 0.0] for _ in range(6)]  # G54..G59
        self._head = [float(head[0]), float(head[1]), 0.0]
        self._switches_closed = self._switches()
        # What tests inspect:
        self.dropped_bytes = 0
        self.lines: list[str] = []  # every line GRBL executed, as filtered
        self.status_queries: list[float] = []  # wall times of '?' requests answered
        self.status_requests = 0  # every '?' that reached GRBL, answered or not
        self.ignored_resets = 0  # Ctrl-X that GRBL threw away (inside an alarm's delay)
        self.resets = 0
        self.coolant = False  # the flood coolant output: the lamp, where a lab wires one to it
        self.coolant_changes: list[tuple[float, bool]] = []  # (wall time, on) at each switch
        self._powered = True
        self._power_on(0.0)

    def _say(self, *lines: str) -> None:
        self._emit("".join(f"{line}\r\n" for line in lines))

    def _power_on(self, now: float) -> None:
        """Power-up or hardware reset: position counts from zero."""
        self._steps = [0, 0, 0]
        self._reset_volatile(now)
        # HOMING_INIT_LOCK (on by default): with homing enabled GRBL starts locked.
        self._state = "Alarm" if self.settings[22] else "Idle"
        self._booting_until = now + self.boot_delay
        self._banner_due = True

    def _booted(self, now: float) -> bool:
        """False while the bootloader runs (or the board has no power); prints the
        banner the moment GRBL starts."""
        if not self._powered or now < self._booting_until:
            return False
        if self._banner_due:
            self._banner_due = False
            self._print_banner()
        return True

    def _hardware_reset(self) -> None:
        now = self._now()
        self._advance(now)
        self._freeze_motion()
        self.resets += 1
        self._power_on(now)

    def _reset_volatile(self, now: float) -> None:
        self._set_coolant(False)  # mc_reset() stops spindle and coolant
        self._rx = bytearray()
        self._line = bytearray()
        self._line_flags: set[str] = set()
        self._blocks: deque[Block] = deque()
        self._hold: Hold | None = None
        self._pending: _Wait | None = None  # what blocks the main loop, if anything
        self._locked = False  # GRBL's critical-event loop: only a reset gets out
        self._alarm_until: float | None = None  # inside report_alarm_message's delay until then
        self._after_alarm: Callable[[], None] | None = None  # what GRBL does once the delay is over
        self._unanswered = False  # a line is in execution: a reset makes it answer "ok"
        self._homing_until: float | None = None
        self._status_deferred = False
        self._wco_counter = 0
        self._ovr_counter = 0
        self._g92 = [0.0, 0.0, 0.0]
        self._coordinate_index = 0
        self._absolute = True
        self._inches = False
        self._motion_mode = 0  # G0 at power-up
        self._feed = 0.0
        self._parser_mm = list(self._machine_mm())

    def _soft_reset(self, now: float) -> None:
        """Ctrl-X: mc_reset(). In motion (or homing) it raises ALARM:3 (6), which
        ends in the reset after the alarm's delay; inside an alarm's delay the
        reset is already flagged, and a limit alarm clears the flag: lost."""
        if self._alarm_until is not None:
            self.ignored_resets += 1
            return
        self._advance(now)
        in_motion = self._in_motion(now) or self._homing_until is not None
        alarm = 6 if self._homing_until is not None else 3
        self._freeze_motion()
        if in_motion:
            self._raise_alarm(alarm, critical=False)
        else:
            self._complete_reset()

    def _complete_reset(self) -> None:
        """The abort reaches main(): a line still in execution returns "ok" on the
        way out, then the RX buffer, planner and parser are reset and the banner
        printed; an alarm state survives (GRBL comes up locked)."""
        if self._unanswered:
            self._say("ok")
        self.resets += 1
        self._reset_volatile(self._now())
        if self._state != "Alarm":
            self._state = "Idle"
        self._print_banner()

    def _print_banner(self) -> None:
        self._say("", f"Grbl {VERSION} ['$' for help]")
        if self._state == "Alarm":
            self._say("[MSG:'$H'|'$X' to unlock]")

    def _raise_alarm(self, code: int, critical: bool) -> None:
        """protocol_exec_rt_system(): ALARM:N, report_alarm_message's delay, then a
        hard or soft limit locks GRBL until a reset; the others end in a reset."""
        self._freeze_motion()
        self._set_coolant(False)  # the alarm comes through mc_reset(), which stops the coolant
        self._pending = None
        self._state = "Alarm"
        self._say(f"ALARM:{code}")
        self._alarm_until = self._now() + self.alarm_delay
        self._after_alarm = self._enter_critical_loop if critical else self._complete_reset

    def _enter_critical_loop(self) -> None:
        """The critical-event loop: any reset flagged so far is cleared first."""
        self._say("[MSG:Reset to continue]")
        self._locked = True

    def _end_alarm_delay(self, now: float) -> None:
        if self._alarm_until is not None and now >= self._alarm_until:
            then, self._alarm_until, self._after_alarm = self._after_alarm, None, None
            then()

    def _motion_settled(self, now: float) -> None:
        if self._homing_until is not None and now >= self._homing_until:
            self._finish_homing(now)
        self._end_alarm_delay(now)

    def _receive(self, data: bytes) -> None:
        now = self._now()
        if not self._booted(now):
            return  # the bootloader swallows whatever comes before GRBL runs
        for byte in data:
            if byte == 0x18:
                self._soft_reset(now)
            elif byte == ord("?"):
                self._status_request(now)
            elif byte == ord("!"):
                self._feed_hold(now)
            elif byte == ord("~"):
                self._cycle_start(now)
            elif byte >= 0x80:
                pass  # extended real-time commands (overrides, jog cancel): not emulated, never buffered
            elif len(self._rx) < RX_BUFFER_SIZE:
                self._rx.append(byte)
            else:
                self.dropped_bytes += 1  # the serial ring buffer is full: GRBL loses the byte
        self._run_main_loop(now)

    def _status_request(self, now: float) -> None:
        self.status_requests += 1
        if self._locked or self._alarm_until is not None:
            return  # the alarm's delay and the critical-event loop serve nothing; a reset clears the request
        if self.status_loss_every and self.status_requests % self.status_loss_every == 0:
            return
        if self._homing_until is not None:
            self._status_deferred = True  # homing does not run the real-time checks
            return
        self.status_queries.append(time.monotonic())
        self._advance(now)
        self._emit(self._status_report(now) + "\r\n")

    def _run_main_loop(self, now: float) -> None:
        """Parse and execute lines from the RX buffer until one blocks."""
        while not self._locked and self._alarm_until is None:
            if self._pending is not None:
                wait = self._pending
                if not wait.ready(now):
                    return
                self._pending = None
                wait.then()  # may block the loop again (a dwell after its buffer sync)
                continue
            line = self._take_line()
            if line is None:
                return
            self._execute(line, now)

    def _take_line(self) -> str | None:
        """Move characters from the RX buffer into the line buffer, filtering them
        the way protocol_main_loop does; return a line at CR or LF."""
        while self._rx:
            c = chr(self._rx.pop(0))
            if c in "\r\n":
                overflow = "overflow" in self._line_flags
                line = self._line.decode("ascii")
                self._line, self._line_flags = bytearray(), set()
                return OVERFLOWED_LINE if overflow else line
            if self._line_flags:  # inside a comment, or overflowed: drop all but a closing ')'
                if c == ")" and "paren" in self._line_flags:
                    self._line_flags.discard("paren")
            elif c <= " " or c == "/":
                pass
            elif c == "(":
                self._line_flags.add("paren")
            elif c == ";":
                self._line_flags.add("semicolon")
            elif len(self._line) >= LINE_BUFFER_SIZE - 1:
                self._line_flags.add("overflow")
            else:
                self._line.append(ord(c.upper()))
        return None

    def _execute(self, line: str, now: float) -> None:
        if line == OVERFLOWED_LINE:
            self._say("error:11")
            return
        self.lines.append(line)
        try:
            if not line:
                done = True
            elif line.startswith("$"):
                done = self._system_command(line, now)
            elif self._state == "Alarm":
                raise GcodeError(9)
            else:
                done = self._gcode(line, now)
        except GcodeError as error:
            self._say(f"error:{error.code}")
            return
        if done:
            self._say("ok")
        else:
            self._unanswered = True

    def _answer_line(self) -> None:
        """The "ok" of a line that finished after blocking the main loop."""
        self._unanswered = False
        self._say("ok")

    def _next_event(self, now: float) -> float:
        events = [self._booting_until if now < self._booting_until else math.inf]
        if self._blocks and self._blocks[0].started is not None:
            block = self._blocks[0]
            events.append(self._hold.stop_time() if self._hold else block.started + block.duration())
        if self._homing_until is not None:
            events.append(self._homing_until)
        if self._pending is not None and self._pending.until is not None:
            events.append(self._pending.until)
        if self._alarm_until is not None:
            events.append(self._alarm_until)
        return min(events)

    def _gcode(self, line: str, now: float) -> bool:
        block = GcodeBlock.from_words(parse_words(line))
        if block.non_modal == 53 and (block.motion if block.motion is not None else self._motion_mode) not in (0, 1):
            raise GcodeError(30)
        if block.inches is not None:
            self._inches = block.inches
        if block.feed is not None:
            self._feed = block.feed * (25.4 if self._inches else 1.0)
        if block.absolute is not None:
            self._absolute = block.absolute
        if block.coordinate_index is not None:
            self._coordinate_index = block.coordinate_index
        if block.motion is not None:
            self._motion_mode = block.motion
        scale = 25.4 if self._inches else 1.0
        axes = {k: v * scale for k, v in block.axes.items()}
        if block.non_modal == 4:
            return self._dwell(block.p, now)
        if block.non_modal == 10:
            return self._sync(lambda: self._set_coordinates(block, axes))
        if block.non_modal == 92:
            self._set_g92(axes)
            return True
        if block.non_modal == 92.1:
            self._g92 = [0.0, 0.0, 0.0]
            self._wco_counter = 0
            return True
        if block.spindle_or_coolant:
            return self._sync(lambda: self._set_coolant(block.coolant) if block.coolant is not None else None)
        if axes:
            return self._motion(axes, block.non_modal == 53, now)
        return True

    def _set_coolant(self, on: bool) -> None:
        """coolant_set_state(): the CNC Shield's CoolEn pin (A3)."""
        if on != self.coolant:
            self.coolant = on
            self.coolant_changes.append((time.monotonic(), on))

    def _work_offset(self) -> list[float]:
        return [c + g for c, g in zip(self.coordinate_systems[self._coordinate_index], self._g92)]

    def _motion(self, axes: dict[str, float], machine: bool, now: float) -> bool:
        if self._motion_mode == MOTION_NONE:
            raise GcodeError(31)
        if self._motion_mode == 1 and self._feed <= 0:
            raise GcodeError(22)
        offset = [0.0, 0.0, 0.0] if machine else self._work_offset()
        target = self._parser_mm[:]
        for i, axis in enumerate(AXES):
            if axis in axes:
                target[i] = axes[axis] + offset[i] if (self._absolute or machine) else target[i] + axes[axis]
        if self.settings[20] and self._beyond_travel(target):
            self._soft_limit(now)
            return False
        return self._queue(lambda: self._plan(target, rapid=self._motion_mode == 0))

    def _soft_limit(self, now: float) -> None:
        """A target beyond travel: bring a running cycle to a controlled stop, then lock."""
        if self._in_motion(now):
            self._feed_hold(now)
            stop = self._hold.stop_time()
            self._pending = _Wait(lambda t: t >= stop, then=lambda: self._raise_alarm(2, critical=True), until=stop)
        else:
            self._raise_alarm(2, critical=True)

    def _queue(self, plan: Callable[[], None]) -> bool:
        """Plan now if the planner has room, else block the main loop until it does."""
        if len(self._blocks) < PLANNER_BLOCKS:
            plan()
            return True
        self._pending = _Wait(lambda t: len(self._blocks) < PLANNER_BLOCKS, then=lambda: (plan(), self._answer_line()))
        return False

    def _sync(self, action: Callable[[], None]) -> bool:
        """protocol_buffer_synchronize(): wait for the planner to empty, then act."""
        if not self._blocks:
            action()
            return True
        self._pending = _Wait(lambda t: not self._blocks, then=lambda: (action(), self._answer_line()))
        return False

    def _dwell(self, seconds: float | None, now: float) -> bool:
        """G4: a buffer sync, then P seconds of doing nothing, then ok."""
        if seconds is None:
            raise GcodeError(28)

        def start_dwell() -> None:
            until = self._now() + seconds
            self._pending = _Wait(lambda t: t >= until, then=self._answer_line, until=until)

        self._pending = _Wait(lambda t: not self._blocks, then=start_dwell)
        return False

    def _set_coordinates(self, block: GcodeBlock, axes: dict[str, float]) -> None:
        index = self._coordinate_index if block.p == 0 else int(block.p) - 1
        system = self.coordinate_systems[index]
        for i, axis in enumerate(AXES):
            if axis in axes:
                system[i] = axes[axis] if block.l_word == 2 else self._parser_mm[i] - self._g92[i] - axes[axis]
        self._wco_counter = 0

    def _set_g92(self, axes: dict[str, float]) -> None:
        system = self.coordinate_systems[self._coordinate_index]
        for i, axis in enumerate(AXES):
            if axis in axes:
                self._g92[i] = self._parser_mm[i] - system[i] - axes[axis]
        self._wco_counter = 0

    def _system_command(self, line: str, now: float) -> bool:
        busy = self._state in ("Run", "Hold") or self._blocks
        if line == "$":
            self._say("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
        elif line == "$$":
            if busy:
                raise GcodeError(8)
            self._say(*(self._format_setting(k) for k in sorted(self.settings)))
        elif line == "$#":
            self._say(*self._offsets_report())
        elif line == "$G":
            self._say(self._parser_state())
        elif line == "$I":
            self._say(f"[VER:{VERSION}.{BUILD}:]", f"[OPT:V,{PLANNER_BLOCKS},{RX_BUFFER_SIZE}]")
        elif line == "$X":
            if self._state == "Alarm":
                self._say("[MSG:Caution: Unlocked]")
                self._state = "Idle"
        elif line == "$H":
            return self._home(now, busy)
        elif match := SETTING_WRITE_RE.match(line):
            if busy:
                raise GcodeError(8)
            self._store_setting(int(match.group(1)), match.group(2))
        else:
            raise GcodeError(3)
        return True

    def _format_setting(self, key: int) -> str:
        value = self.settings[key]
        return f"${key}={int(value)}" if key in INTEGER_SETTINGS else f"${key}={value:.3f}"

    def _store_setting(self, key: int, text: str) -> None:
        if not NUMBER_RE.fullmatch(text):
            raise GcodeError(2)
        value = float(text)
        if key not in self.settings:
            raise GcodeError(3)
        if value < 0:
            raise GcodeError(4)
        if key == 0 and value < 3:
            raise GcodeError(6)
        if key == 20 and value and not self.settings[22]:
            raise GcodeError(10)
        axis = key % 10
        if 100 <= key <= 112 and axis < 3:
            steps = value if key < 110 else self.settings[100 + axis]
            rate = value if key >= 110 else self.settings[110 + axis]
            if steps * rate > MAX_STEP_RATE_HZ * 60:
                raise GcodeError(12)
        self.settings[key] = int(value) if key in INTEGER_SETTINGS else value

    def _offsets_report(self) -> list[str]:
        def axes(values: list[float]) -> str:
            return ",".join(f"{v:.3f}" for v in values)

        systems = [f"[G{54 + i}:{axes(s)}]" for i, s in enumerate(self.coordinate_systems)]
        return systems + [
            "[G28:0.000,0.000,0.000]",
            "[G30:0.000,0.000,0.000]",
            f"[G92:{axes(self._g92)}]",
            "[TLO:0.000]",
            "[PRB:0.000,0.000,0.000:0]",
        ]

    def _parser_state(self) -> str:
        motion = {0: "G0", 1: "G1", MOTION_NONE: "G80"}[self._motion_mode]
        return (
            f"[GC:{motion} G{54 + self._coordinate_index} G17 {'G20' if self._inches else 'G21'} "
            f"{'G90' if self._absolute else 'G91'} G94 M5 {'M8' if self.coolant else 'M9'} T0 F{self._feed:g} S0]"
        )

    def _home(self, now: float, busy: bool) -> bool:
        if not self.settings[22]:
            raise GcodeError(5)
        if busy:
            raise GcodeError(8)
        self._state = "Home"
        self._homing_until = now + self._homing_duration()
        self._pending = _Wait(lambda t: False, then=lambda: None)  # _finish_homing ends it
        return False

    def _finish_homing(self, now: float) -> None:
        self._homing_until = None
        self._pending = None
        if not self._switches_in_reach():
            self._fail_homing(9)
            return
        self._pull_off_switches()
        self._parser_mm = list(self._machine_mm())
        self._state = "Idle"
        self._answer_line()
        self._answer_deferred_status(now)

    def _fail_homing(self, code: int) -> None:
        """limits_go_home() failing: alarm, then mc_reset() brings GRBL up locked
        (``$H`` answers its leftover "ok" first)."""
        self._raise_alarm(code, critical=False)

    def _answer_deferred_status(self, now: float) -> None:
        if self._status_deferred:
            self._status_deferred = False
            self._status_request(now)

    def _state_text(self, now: float) -> str:
        if self._state == "Hold":
            return "Hold:0" if self._hold is None or now >= self._hold.stop_time() else "Hold:1"
        return self._state

    def _status_report(self, now: float) -> str:
        mask = int(self.settings[10])
        machine = self._machine_mm()
        offset = self._work_offset()
        position = machine if mask & 1 else tuple(m - o for m, o in zip(machine, offset))
        parts = [self._state_text(now), f"{'MPos' if mask & 1 else 'WPos'}:{_axes(position)}"]
        if mask & 2:
            parts.append(f"Bf:{PLANNER_BLOCKS - len(self._blocks)},{RX_BUFFER_SIZE - len(self._rx)}")
        parts.append(f"FS:{self._current_speed(now) * 60:.0f},0")
        parts.extend(self._refreshed_fields(offset))
        return "<" + "|".join(parts) + ">"

    def _refreshed_fields(self, offset: list[float]) -> list[str]:
        """WCO and Ov come only every so many reports (report.c's refresh counters)."""
        busy = "busy" if self._state in ("Run", "Hold", "Home") else "idle"
        fields = []
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = REPORT_WCO_REFRESH[busy] - 1
            if self._ovr_counter == 0:
                self._ovr_counter = 1  # not in the same report as WCO
            fields.append(f"WCO:{_axes(offset)}")
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = REPORT_OVR_REFRESH[busy] - 1
            fields.append("Ov:100,100,100")
            if self.coolant:
                fields.append("A:F")  # accessory states ride with the overrides
        return fields

    @abc.abstractmethod
    def _now(self) -> float:
        """Emulated seconds (the transport's clock)."""

    @abc.abstractmethod
    def _emit(self, text: str) -> None:
        """Send text to the host (the transport's)."""


@dataclass
class _Wait:
    """What blocks GRBL's main loop: done when ``ready(now)``, then ``then()`` runs.
    ``until`` is when it will be ready, where that is known in advance."""

    ready: Callable[[float], bool]
    then: Callable[[], object]
    until: float | None = None


def _axes(values) -> str:
    return ",".join(f"{v:.3f}" for v in values)
