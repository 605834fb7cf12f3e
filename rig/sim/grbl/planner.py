"""The emulated GRBL's motion: planned blocks run in time, feed holds brake
them, limit switches close on the way, and the homing cycle's travel.

``GrblPlanner`` is the bottom layer of the emulator (the machine state and the
pty stand on it). It moves the head and counts steps; what an alarm or a
finished homing cycle means for GRBL is the machine's, reached through the
two hooks at the end of this class.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

from rig.sim.devices import AxisMotion

PLANNER_BLOCKS = 15  # BLOCK_BUFFER_SIZE 16, one kept free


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


class GrblPlanner(abc.ABC):
    """Blocks, holds, switches and homing travel over the machine's settings
    (``settings``), steps (``_steps``) and the physical head (``_head``)."""

    settings: dict[int, float]
    limit_switches: tuple[float, float] | None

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
        self._motion_settled(now)

    def _freeze_motion(self) -> None:
        self._blocks.clear()
        self._hold = None
        self._homing_until = None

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

    def _current_speed(self, now: float) -> float:
        if not self._blocks or self._blocks[0].started is None:
            return 0.0
        if self._hold is not None:
            t = min(now, self._hold.stop_time()) - self._hold.started
            return max(self._hold.speed - self._hold.deceleration * t, 0.0)
        return self._blocks[0].speed(now - self._blocks[0].started)

    def _beyond_travel(self, target: list[float]) -> bool:
        # Machine space is all negative after homing; $13x are the travel lengths.
        return any(t > 0 or t < -self.settings[130 + i] for i, t in enumerate(target))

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

    def _switch_distance(self, axis: int) -> float | None:
        if self.limit_switches is None:
            return None
        return abs(self.limit_switches[axis] - self._head[axis])

    def _homing_duration(self) -> float:
        """Seek at $25 to the switches (at most 1.5 x $13x), then pull off, locate at
        $24 and pull off again ($27) with the $26 debounce in between."""
        seek, feed, pull_off = self.settings[25] / 60, self.settings[24] / 60, self.settings[27]
        search = [self._switch_distance(a) for a in (0, 1)]
        reach = [
            d if d is not None and d <= 1.5 * self.settings[130 + a] else 1.5 * self.settings[130 + a]
            for a, d in enumerate(search)
        ]
        return max(reach) / seek + 2 * pull_off / seek + 2 * pull_off / feed + 4 * self.settings[26] / 1000

    def _switches_in_reach(self) -> bool:
        """Homing finds both switches within 1.5 x $13x of travel."""
        return all(
            d is not None and d <= 1.5 * self.settings[130 + a]
            for a, d in enumerate(self._switch_distance(a) for a in (0, 1))
        )

    def _pull_off_switches(self) -> None:
        """The end of homing: each axis pulled off its switch by $27, its machine
        position counted from there (0 at the switch side, -$13x at the other)."""
        pull_off = self.settings[27]
        for axis in (0, 1):
            negative = bool(int(self.settings[23]) & (1 << axis))
            self._head[axis] = self.limit_switches[axis] + (pull_off if negative else -pull_off)
            machine = (pull_off - self.settings[130 + axis]) if negative else -pull_off
            self._steps[axis] = round(machine * self.settings[100 + axis])
        self._switches_closed = self._switches()  # limits are off while homing: these edges do not count

    @abc.abstractmethod
    def _raise_alarm(self, code: int, critical: bool) -> None:
        """A hard limit tripped: GRBL's alarm (the machine's)."""

    @abc.abstractmethod
    def _motion_settled(self, now: float) -> None:
        """The planner has run up to ``now``: what waits on motion may go on (the machine's)."""
