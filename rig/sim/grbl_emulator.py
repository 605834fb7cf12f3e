"""A GRBL 1.1 controller on a pseudo-terminal, for tests and for trying the rig
without hardware.

``GrblEmulator`` opens a pty and serves its master end from a thread; a host
opens ``emulator.port`` with pyserial exactly as it would open ``/dev/ttyACM0``.
What it does as GRBL 1.1h documents (gnea/grbl doc/markdown, source 1.1h):

* the banner ``Grbl 1.1h ['$' for help]`` after a reset, and
  ``[MSG:'$H'|'$X' to unlock]`` when it comes up locked (homing enabled);
* a DTR reset when the host opens the port: the pty is in packet mode and
  pyserial's ``open()`` flushes its input, which the master sees as a
  TIOCPKT_FLUSHREAD packet; the board then "boots" (``boot_delay``) and prints
  the banner. (So a host that flushes its input mid-session resets the board
  too; this project's driver never does.) ``reset_on_open=False`` plays an
  adapter without DTR;
* ``ok`` / ``error:N`` per line; lines filtered as GRBL does (spaces and
  comments dropped, upper-cased, 80-character line buffer: error:11); ``\\r`` and
  ``\\n`` each end a line;
* the real-time commands ``?`` (status report with MPos/WPos by ``$10``, Bf,
  FS, WCO and Ov at GRBL's refresh counts), ``!`` feed hold (Hold:1 while
  decelerating, Hold:0 once stopped), ``~`` resume and Ctrl-X soft reset
  (ALARM:3 if in motion; position kept; G92 and modal state cleared);
* a 128-byte RX buffer that GRBL drains only while it is not blocked (planner
  full at 15 blocks, dwell, buffer sync); bytes beyond it are dropped;
* motion in real time divided by ``speedup``: each block a trapezoid limited
  by F, ``$110-$112`` and ``$120-$122`` along the path (blocks start and end at
  rest: GRBL's junction blending is not modelled), positions in whole steps;
* soft limits (``$20``, machine space ``[-$13x, 0]``, ALARM:2), hard limits
  (``$21``, ALARM:1 when the head reaches a switch) with the critical lock that
  answers nothing but a reset, and homing (``$H``, ALARM:9 without switches);
* every alarm as report.c and protocol.c print it: ``ALARM:N``, then GRBL sits
  in report_alarm_message's delay (``alarm_delay``, 500 ms on the board) and
  answers nothing; a hard or soft limit then clears any reset that came in the
  meantime ("Disable any existing reset") and prints ``[MSG:Reset to
  continue]``, and only a reset after that gets it out; the other alarms
  (ALARM:3 after a reset in motion, a failed homing cycle) end in the reset
  that raised them;
* a reset that aborts a line still in execution (a soft-limited move, a move
  waiting for planner room, a dwell, ``$H``) lets that line finish with a
  leftover ``ok`` before the banner, and the reset empties the RX buffer;
* now and then a ``?`` that goes unanswered (``status_loss_every``: GRBL's
  serial interrupt is off while it writes EEPROM, and a USB link can drop a
  byte);
* a power cycle forgets position and G92 but keeps the EEPROM ($ settings,
  G54-G59); a soft reset keeps the position.

G-code subset: G0 G1 G4 G10 L2/L20 G17-G19 G20 G21 G53 G54-G59 G80 G90 G91 G92
G92.1 G94, M5 M8 M9 (the flood coolant output, which a lab wires to its lamp:
set after a buffer sync, off after every reset and alarm as in mc_reset()),
words F L N P X Y Z. Other G-codes (arcs, probing, G28...)
answer error:20 where a real GRBL would run them; ``$C``, ``$J=``, ``$N``,
``$SLP``, ``$RST`` answer error:3; overrides are ignored.

Run ``python -m rig.sim.grbl_emulator --link /tmp/grbl`` to serve one until
Ctrl-C, then point the site's gimbal port at ``/tmp/grbl``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import math
import os
import re
import select
import signal
import struct
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rig.sim.devices import AxisMotion

VERSION = "1.1h"
BUILD = "20190830"
TIOCPKT = getattr(termios, "TIOCPKT", 0x5420)
TIOCPKT_FLUSHREAD = 0x01
RX_BUFFER_SIZE = 128
PLANNER_BLOCKS = 15  # BLOCK_BUFFER_SIZE 16, one kept free
LINE_BUFFER_SIZE = 80
MAX_STEP_RATE_HZ = 30000
AXES = "XYZ"
REPORT_WCO_REFRESH = {"busy": 30, "idle": 10}
REPORT_OVR_REFRESH = {"busy": 20, "idle": 10}

# GRBL 1.1's defaults.h (DEFAULTS_GENERIC); settings live in the emulated EEPROM.
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 250.0, 101: 250.0, 102: 250.0, 110: 500.0, 111: 500.0, 112: 500.0,
    120: 10.0, 121: 10.0, 122: 10.0, 130: 200.0, 131: 200.0, 132: 200.0,
}
INTEGER_SETTINGS = frozenset({0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32})
MOTION_NONE = 80  # G80: no motion mode
OVERFLOWED_LINE = "\0"  # what _take_line returns for a line longer than the line buffer
NUMBER_RE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)")
SETTING_WRITE_RE = re.compile(r"^\$(\d+)=(.*)$")


class GcodeError(Exception):
    """A line GRBL refuses: carries the error code it answers."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


@dataclass
class Block:
    """One planned straight move in machine coordinates (mm), rest to rest."""

    start: tuple[float, ...]
    end: tuple[float, ...]
    profile: AxisMotion  # along the path: speed (mm/s) and acceleration (mm/s^2)
    started: float | None = None  # emulated time the block began executing

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def duration(self) -> float:
        return self.profile.duration(self.length)

    def point(self, s: float) -> tuple[float, ...]:
        f = 0.0 if self.length == 0 else min(max(s / self.length, 0.0), 1.0)
        return tuple(a + f * (b - a) for a, b in zip(self.start, self.end))

    def covered(self, t: float) -> float:
        return self.profile.travelled(self.length, t)

    def speed(self, t: float) -> float:
        """Path speed (mm/s) ``t`` seconds into the block."""
        total, a = self.duration(), self.profile.acceleration
        if t <= 0 or t >= total:
            return 0.0
        return min(a * t, self.profile.max_speed, a * (total - t))


@dataclass
class Hold:
    """A feed hold: the head brakes from ``speed`` at ``started`` to a stop."""

    started: float
    position: float  # path distance into the block when the hold began
    speed: float
    deceleration: float

    def stop_time(self) -> float:
        return self.started + (self.speed / self.deceleration if self.deceleration > 0 else 0.0)

    def covered(self, now: float) -> float:
        t = min(max(now - self.started, 0.0), self.stop_time() - self.started)
        return self.position + self.speed * t - 0.5 * self.deceleration * t * t


class GrblEmulator:
    """GRBL 1.1 on a pty. ``head`` is where the motors physically are (degrees
    with the driver's units), which GRBL's count follows until power is lost.
    ``limit_switches`` are the head positions where the X and Y switches close
    (on the homing side, positive unless ``$23`` inverts an axis); None: no switches."""

    def __init__(self, link: str | os.PathLike | None = None, *, speedup: float = 1.0,
                 settings: dict[int, float] | None = None, reset_on_open: bool = True,
                 boot_delay: float = 0.5, alarm_delay: float = 0.5, status_loss_every: int = 0,
                 head: tuple[float, float] = (0.0, 0.0), limit_switches: tuple[float, float] | None = None):
        if speedup <= 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.link = Path(link) if link is not None else None
        self.speedup = speedup
        self.reset_on_open = reset_on_open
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
        self._lock = threading.RLock()
        self._t0 = time.monotonic()
        self._wake_r, self._wake_w = os.pipe()
        self._master: int | None = None
        self._slave_name = ""
        self._host_open = False
        self._powered = True
        self._requests: deque[Callable[[], None]] = deque()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._power_on(0.0)
        self._open_pty()

    # -- the host-facing surface ----------------------------------------------------------------

    @property
    def port(self) -> str:
        """What a host opens: the link path if one was given, else the pty itself."""
        return str(self.link) if self.link is not None else self._slave_name

    def start(self) -> "GrblEmulator":
        self._thread = threading.Thread(target=self._serve, name="grbl-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        with self._lock:
            self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> "GrblEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def unplug(self, power_loss: bool = True) -> None:
        """Pull the USB cable: the pty (and the link) vanish. A USB-powered Uno
        loses power with it: the motors stop where they are and GRBL forgets."""
        self._request(lambda: self._do_unplug(power_loss))

    def plug_in(self) -> None:
        """Plug the cable back: a new pty appears at the same link path."""
        self._request(self._do_plug_in)

    def head(self) -> tuple[float, float]:
        """Where the motors physically are now."""
        with self._lock:
            self._advance(self._now())
            return self._head[0], self._head[1]

    def machine_position(self) -> tuple[float, float]:
        with self._lock:
            self._advance(self._now())
            x, y, _ = self._machine_mm()
            return x, y

    # -- the thread --------------------------------------------------------------------------------

    def _serve(self) -> None:
        while True:
            with self._lock:
                while self._requests:
                    self._requests.popleft()()
                if self._stopping:
                    return
                now = self._now()
                self._advance(now)
                if self._booted(now):
                    self._run_main_loop(now)
                timeout = self._poll_timeout(now)
                watch = [self._wake_r] + ([self._master] if self._master is not None and self._host_open else [])
            readable, _, _ = select.select(watch, [], [], timeout)
            if self._wake_r in readable:
                os.read(self._wake_r, 4096)
            with self._lock:
                self._read_host()

    def _request(self, action: Callable[[], None]) -> None:
        done = threading.Event()

        def run() -> None:
            action()
            done.set()

        with self._lock:
            self._requests.append(run)
        self._wake()
        if self._thread is None or not self._thread.is_alive():
            with self._lock:
                self._requests.popleft()()
        elif not done.wait(timeout=5):
            raise RuntimeError("the GRBL emulator thread did not answer")

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def _poll_timeout(self, now: float) -> float:
        """Wall seconds until something happens inside GRBL (a block ends, a dwell
        or boot finishes), capped so a closed host is noticed when it opens."""
        cap = 0.05 if self._host_open else 0.01
        return max(0.0005, min(cap, (self._next_event(now) - now) / self.speedup))

    # -- the pty -------------------------------------------------------------------------------

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._slave_name = os.ttyname(slave)
        os.close(slave)  # only the host holds the slave: its close shows as EIO on the master
        fcntl.ioctl(master, TIOCPKT, struct.pack("i", 1))
        os.set_blocking(master, False)
        self._master = master
        self._host_open = False
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(self._slave_name)

    def _close_pty(self) -> None:
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        if self._master is not None:
            with contextlib.suppress(OSError):
                os.close(self._master)
        self._master, self._host_open = None, False

    def _do_unplug(self, power_loss: bool) -> None:
        self._close_pty()
        if power_loss:
            self._advance(self._now())
            self._freeze_motion()
            self._powered = False

    def _do_plug_in(self) -> None:
        self._open_pty()
        if not self._powered:
            self._powered = True
            self._power_on(self._now())

    def _read_host(self) -> None:
        """Take what the host sent. In packet mode each read is one control byte
        or 0 followed by data; EIO means no host has the port open."""
        if self._master is None:
            return
        try:
            packet = os.read(self._master, 4096)
        except BlockingIOError:
            packet = b""  # open, nothing sent
        except OSError as error:
            if error.errno != errno.EIO:
                raise
            self._host_open = False
            return
        # pyserial's open() flushes input: a FLUSHREAD packet. It also marks a reopen
        # whose close this thread did not see, so it counts as the DTR edge too.
        opened = not self._host_open or (packet[:1] not in (b"", b"\0") and packet[0] & TIOCPKT_FLUSHREAD)
        self._host_open = True
        if opened and self.reset_on_open:
            self._hardware_reset()  # DTR pulses the Uno's reset line when the port opens
        if packet[:1] == b"\0":
            self._receive(packet[1:])

    def _emit(self, text: str) -> None:
        if self._master is None or not self._host_open:
            return  # nobody listening: lost, as on a real USB serial adapter
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, text.encode("ascii"))

    def _say(self, *lines: str) -> None:
        self._emit("".join(f"{line}\r\n" for line in lines))

    # -- resets --------------------------------------------------------------------------------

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

    # -- bytes in ------------------------------------------------------------------------------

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

    def _feed_hold(self, now: float) -> None:
        if self._locked or self._state in ("Alarm", "Home") or self._hold is not None:
            return
        self._advance(now)
        if self._blocks and self._blocks[0].started is not None:
            block = self._blocks[0]
            t = now - block.started
            self._hold = Hold(now, block.covered(t), block.speed(t), block.profile.acceleration)
        else:
            self._hold = Hold(now, 0.0, 0.0, 0.0)  # idle: the hold is complete at once
        self._state = "Hold"

    def _cycle_start(self, now: float) -> None:
        if self._hold is None or now < self._hold.stop_time():
            return  # resume only once the hold has come to a stop
        if self._blocks and self._blocks[0].started is not None:
            block = self._blocks[0]
            stop = block.point(self._hold.covered(now))
            self._blocks[0] = Block(stop, block.end, block.profile, started=now)
        self._hold = None
        self._state = "Run" if self._blocks else "Idle"

    # -- the main loop -------------------------------------------------------------------------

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

    # -- motion --------------------------------------------------------------------------------

    def _machine_mm(self) -> tuple[float, float, float]:
        return tuple(s / self.settings[100 + i] for i, s in enumerate(self._steps))

    def _in_motion(self, now: float) -> bool:
        moving_block = bool(self._blocks) and self._blocks[0].started is not None
        return moving_block and (self._hold is None or now < self._hold.stop_time())

    def _set_position_mm(self, mm: tuple[float, ...]) -> None:
        """Move the counted steps to ``mm`` and the physical head with them."""
        new_steps = [round(v * self.settings[100 + i]) for i, v in enumerate(mm)]
        for i in range(3):
            self._head[i] += (new_steps[i] - self._steps[i]) / self.settings[100 + i]
        self._steps = new_steps

    def _advance(self, now: float) -> None:
        """Run the planner up to ``now``: finish blocks, start the next, brake a hold."""
        while self._blocks and not self._locked:
            block = self._blocks[0]
            if block.started is None:
                block.started = now
            if self._hold is not None:
                self._set_position_mm(block.point(self._hold.covered(now)))
                self._hard_limit_check()
                return
            elapsed = now - block.started
            if elapsed < block.duration():
                self._set_position_mm(block.point(block.covered(elapsed)))
                self._hard_limit_check()
                return
            self._set_position_mm(block.end)
            self._blocks.popleft()
            if self._hard_limit_check():
                return
            if self._blocks:
                self._blocks[0].started = block.started + block.duration()
        if self._state == "Run" and not self._blocks:
            self._state = "Idle"
        if self._homing_until is not None and now >= self._homing_until:
            self._finish_homing(now)
        self._end_alarm_delay(now)

    def _freeze_motion(self) -> None:
        self._blocks.clear()
        self._hold = None
        self._homing_until = None

    def _switches(self) -> tuple[bool, bool]:
        """Which limit switches are closed (the head at or beyond them)."""
        if self.limit_switches is None:
            return False, False
        closed = []
        for axis in (0, 1):
            negative = bool(int(self.settings[23]) & (1 << axis))
            head, switch = self._head[axis], self.limit_switches[axis]
            closed.append(head <= switch if negative else head >= switch)
        return closed[0], closed[1]

    def _hard_limit_check(self) -> bool:
        """GRBL's limit pin-change interrupt: any edge, closing or opening, halts
        everything with ALARM:1 (HARD_LIMIT_FORCE_STATE_CHECK is off by default)."""
        switches = self._switches()
        changed = [a for a in (0, 1) if switches[a] != self._switches_closed[a]]
        self._switches_closed = switches
        if not changed or not self.settings[21] or self._state == "Alarm":
            return False
        for axis in changed:
            if switches[axis]:  # the motors stop where the switch closes, not where this check finds them
                overshoot = self._head[axis] - self.limit_switches[axis]
                self._head[axis] -= overshoot
                self._steps[axis] -= round(overshoot * self.settings[100 + axis])
                self._switches_closed = self._switches()
        self._raise_alarm(1, critical=True)
        return True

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

    def _plan(self, target_mm: list[float], rapid: bool) -> None:
        start = self._parser_mm[:]
        self._parser_mm = target_mm[:]
        delta = [b - a for a, b in zip(start, target_mm)]
        length = math.hypot(*delta)
        if length < 0.5 / max(self.settings[100], self.settings[101], self.settings[102]):
            return  # GRBL drops zero-length blocks
        unit = [d / length for d in delta]
        limit_rate = min(self.settings[110 + i] / abs(u) for i, u in enumerate(unit) if u)
        limit_accel = min(self.settings[120 + i] / abs(u) for i, u in enumerate(unit) if u)
        rate = limit_rate if rapid else min(self._feed, limit_rate)
        self._blocks.append(Block(tuple(start), tuple(target_mm), AxisMotion(rate / 60.0, limit_accel)))
        if self._hold is None:
            self._state = "Run"

    # -- G-code ------------------------------------------------------------------------------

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

    def _beyond_travel(self, target: list[float]) -> bool:
        # Machine space is all negative after homing; $13x are the travel lengths.
        return any(t > 0 or t < -self.settings[130 + i] for i, t in enumerate(target))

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

    def _set_coordinates(self, block: "GcodeBlock", axes: dict[str, float]) -> None:
        index = self._coordinate_index if block.p == 0 else int(block.p) - 1
        system = self.coordinate_systems[index]
        for i, axis in enumerate(AXES):
            if axis in axes:
                system[i] = axes[axis] if block.l == 2 else self._parser_mm[i] - self._g92[i] - axes[axis]
        self._wco_counter = 0

    def _set_g92(self, axes: dict[str, float]) -> None:
        system = self.coordinate_systems[self._coordinate_index]
        for i, axis in enumerate(AXES):
            if axis in axes:
                self._g92[i] = self._parser_mm[i] - system[i] - axes[axis]
        self._wco_counter = 0

    # -- $ commands ----------------------------------------------------------------------------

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
        return systems + ["[G28:0.000,0.000,0.000]", "[G30:0.000,0.000,0.000]", f"[G92:{axes(self._g92)}]",
                          "[TLO:0.000]", "[PRB:0.000,0.000,0.000:0]"]

    def _parser_state(self) -> str:
        motion = {0: "G0", 1: "G1", MOTION_NONE: "G80"}[self._motion_mode]
        return (f"[GC:{motion} G{54 + self._coordinate_index} G17 {'G20' if self._inches else 'G21'} "
                f"{'G90' if self._absolute else 'G91'} G94 M5 {'M8' if self.coolant else 'M9'} T0 F{self._feed:g} S0]")

    # -- homing ----------------------------------------------------------------------------------

    def _home(self, now: float, busy: bool) -> bool:
        if not self.settings[22]:
            raise GcodeError(5)
        if busy:
            raise GcodeError(8)
        self._state = "Home"
        self._homing_until = now + self._homing_duration()
        self._pending = _Wait(lambda t: False, then=lambda: None)  # _finish_homing ends it
        return False

    def _switch_distance(self, axis: int) -> float | None:
        if self.limit_switches is None:
            return None
        return abs(self.limit_switches[axis] - self._head[axis])

    def _homing_duration(self) -> float:
        """Seek at $25 to the switches (at most 1.5 x $13x), then pull off, locate at
        $24 and pull off again ($27) with the $26 debounce in between."""
        seek, feed, pull_off = self.settings[25] / 60, self.settings[24] / 60, self.settings[27]
        search = [self._switch_distance(a) for a in (0, 1)]
        reach = [d if d is not None and d <= 1.5 * self.settings[130 + a] else 1.5 * self.settings[130 + a]
                 for a, d in enumerate(search)]
        return max(reach) / seek + 2 * pull_off / seek + 2 * pull_off / feed + 4 * self.settings[26] / 1000

    def _finish_homing(self, now: float) -> None:
        self._homing_until = None
        self._pending = None
        found = [d is not None and d <= 1.5 * self.settings[130 + a]
                 for a, d in enumerate(self._switch_distance(a) for a in (0, 1))]
        if not all(found):
            self._fail_homing(9)
            return
        pull_off = self.settings[27]
        for axis in (0, 1):
            negative = bool(int(self.settings[23]) & (1 << axis))
            self._head[axis] = self.limit_switches[axis] + (pull_off if negative else -pull_off)
            machine = (pull_off - self.settings[130 + axis]) if negative else -pull_off
            self._steps[axis] = round(machine * self.settings[100 + axis])
        self._parser_mm = list(self._machine_mm())
        self._switches_closed = self._switches()  # limits are off while homing: these edges do not count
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

    # -- status reports --------------------------------------------------------------------------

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

    def _current_speed(self, now: float) -> float:
        if not self._blocks or self._blocks[0].started is None:
            return 0.0
        if self._hold is not None:
            t = min(now, self._hold.stop_time()) - self._hold.started
            return max(self._hold.speed - self._hold.deceleration * t, 0.0)
        return self._blocks[0].speed(now - self._blocks[0].started)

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


@dataclass
class _Wait:
    """What blocks GRBL's main loop: done when ``ready(now)``, then ``then()`` runs.
    ``until`` is when it will be ready, where that is known in advance."""

    ready: Callable[[float], bool]
    then: Callable[[], object]
    until: float | None = None


def _axes(values) -> str:
    return ",".join(f"{v:.3f}" for v in values)


def parse_words(line: str) -> list[tuple[str, float, str]]:
    """Split a filtered G-code line into (letter, value, digits) words."""
    words, i = [], 0
    while i < len(line):
        letter = line[i]
        if not ("A" <= letter <= "Z"):
            raise GcodeError(1)
        match = NUMBER_RE.match(line, i + 1)
        if not match:
            raise GcodeError(2)
        words.append((letter, float(match.group()), match.group()))
        i = match.end()
    return words


# Modal groups of the G-codes the emulator runs (gcode.h); two from one group in a block: error:21.
G_GROUPS = {0: "motion", 1: "motion", 80: "motion", 4: "non_modal", 10: "non_modal", 53: "non_modal",
            92: "non_modal", 92.1: "non_modal", 17: "plane", 18: "plane", 19: "plane", 20: "units",
            21: "units", 90: "distance", 91: "distance", 94: "feed_mode",
            **{54 + i: "coordinates" for i in range(6)}}
M_GROUPS = {5: "spindle", 8: "coolant", 9: "coolant"}
VALUE_LETTERS = frozenset("FLNPXYZ")
NON_NEGATIVE = frozenset("FNP")


@dataclass
class GcodeBlock:
    """One parsed line: the modal changes it asks for and its value words."""

    motion: int | None = None
    non_modal: float | None = None  # 4, 10, 53, 92 or 92.1
    absolute: bool | None = None
    inches: bool | None = None
    coordinate_index: int | None = None
    feed: float | None = None
    p: float | None = None
    l: float | None = None
    axes: dict[str, float] | None = None
    spindle_or_coolant: bool = False
    coolant: bool | None = None  # M8 flood on, M9 off

    @classmethod
    def from_words(cls, words: list[tuple[str, float, str]]) -> "GcodeBlock":
        block, groups, letters = cls(axes={}), set(), set()
        for letter, value, _ in words:
            if letter in "GM":
                block._command(letter, value, groups)
            else:
                if letter in letters:
                    raise GcodeError(25)
                letters.add(letter)
                block._value(letter, value)
        block._check()
        return block

    def _command(self, letter: str, value: float, groups: set[str]) -> None:
        table = G_GROUPS if letter == "G" else M_GROUPS
        code = int(value) if value.is_integer() else round(value, 1)
        if code not in table:
            raise GcodeError(20)
        if table[code] in groups:
            raise GcodeError(21)
        groups.add(table[code])
        if letter == "M":
            self.spindle_or_coolant = True
            if code in (8, 9):
                self.coolant = code == 8
        elif table[code] == "motion":
            self.motion = code
        elif table[code] == "non_modal":
            self.non_modal = code
        elif table[code] == "units":
            self.inches = code == 20
        elif table[code] == "distance":
            self.absolute = code == 90
        elif table[code] == "coordinates":
            self.coordinate_index = code - 54

    def _value(self, letter: str, value: float) -> None:
        if letter not in VALUE_LETTERS:
            raise GcodeError(20)
        if letter in NON_NEGATIVE and value < 0:
            raise GcodeError(4)
        if letter == "N" and value > 10_000_000:
            raise GcodeError(27)
        if letter in AXES:
            self.axes[letter] = value
        elif letter == "F":
            self.feed = value
        elif letter == "P":
            self.p = value
        elif letter == "L":
            self.l = value

    def _check(self) -> None:
        """The block-level checks of gc_execute_line that the subset needs."""
        if self.non_modal in (10, 92) and self.axes and self.motion is not None:
            raise GcodeError(24)
        if self.non_modal in (10, 92) and not self.axes:
            raise GcodeError(26)
        if self.non_modal == 10:
            if self.l is None or self.p is None:
                raise GcodeError(28)
            if self.l not in (2, 20):
                raise GcodeError(20)
            if not self.p.is_integer():
                raise GcodeError(23)
            if self.p > 6:
                raise GcodeError(29)
        if (self.p is not None and self.non_modal not in (4, 10)) or (self.l is not None and self.non_modal != 10):
            raise GcodeError(36)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rig.sim.grbl_emulator",
        description="Serve an emulated GRBL 1.1 gimbal controller on a pseudo-terminal until Ctrl-C, "
                    "so `selfcam rig check` can run without hardware.")
    parser.add_argument("--link", default="/tmp/selfcam-grbl",
                        help="path of the symlink to the pty that the site's gimbal port names "
                             "(default: %(default)s)")
    parser.add_argument("--speedup", type=float, default=1.0,
                        help="emulated seconds per wall-clock second (default: %(default)s, real time)")
    parser.add_argument("--no-dtr", action="store_true",
                        help="behave like an adapter without DTR: opening the port does not reset the board")
    args = parser.parse_args(argv)
    emulator = GrblEmulator(args.link, speedup=args.speedup, reset_on_open=not args.no_dtr,
                            settings={100: 1 / 0.107, 101: 1 / 0.057, 110: 1800, 111: 1200, 120: 60, 121: 40})
    signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops it as cleanly as Ctrl-C: the link goes too
    with emulator:
        print(f"GRBL {VERSION} emulator on {emulator.port} (speed-up x{args.speedup:g}); Ctrl-C to stop",
              flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    raise SystemExit(main())
