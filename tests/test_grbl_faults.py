"""GRBL 1.1h's fault behaviour, emulated where the driver's recovery depends on
it, and the driver's recovery from each fault, over real pseudo-terminals:
the alarm's delay that throws an early reset away, the leftover "ok" before the
banner, unanswered lines and status queries, and a port that never comes back."""

from __future__ import annotations

import time

import pytest
import serial

from rig.gimbal import GimbalError, GimbalGone, GimbalLimits
from rig.grbl import GrblAlarm, GrblGimbal
from rig.sim.grbl_emulator import GrblEmulator

pytestmark = pytest.mark.timeout(60)

RIG_SETTINGS = {110: 1800, 111: 1200, 120: 60, 121: 40}
HOMING = {**RIG_SETTINGS, 22: 1, 20: 1, 25: 3000, 130: 190, 131: 110}
FAST = dict(banner_timeout=0.5, status_interval=0.02, command_timeout=2.0, move_timeout=10.0)
HOMED = dict(homing=True, homed_position=(94.0, 24.0), limits=GimbalLimits(-100, 100, -90, 30))


def homing_emulator(tmp_path, alarm_delay: float = 0.5, speedup: float = 25, **kwargs) -> GrblEmulator:
    """Switches at pan 95, tilt 25; GRBL's travel is pan -95..95, tilt -85..25 once homed."""
    return GrblEmulator(tmp_path / "tty", speedup=speedup, boot_delay=0.2, settings=HOMING,
                        alarm_delay=alarm_delay, head=(10.0, -20.0), limit_switches=(95.0, 25.0), **kwargs)


def raw_port(emu: GrblEmulator) -> serial.Serial:
    port = serial.Serial(emu.port, 115200, timeout=3.0)
    assert b"Grbl 1.1h ['$' for help]" in port.read_until(b"help]\r\n")
    return port


def lines_until(port: serial.Serial, end: bytes, data: bytes = b"") -> list[str]:
    port.write(data)
    return port.read_until(end).decode().split("\r\n")


# -- the emulator: what GRBL 1.1h does ------------------------------------------------------------

def test_a_soft_limit_alarm_throws_away_a_reset_sent_before_reset_to_continue(tmp_path):
    with homing_emulator(tmp_path, alarm_delay=5.0, speedup=10) as emu, raw_port(emu) as port:  # 0.5 s wall
        assert "ok" in lines_until(port, b"ok\r\n", b"$H\n")
        port.write(b"G1 X-200 F1000\n")  # beyond GRBL's 190 degrees of travel
        assert port.read_until(b"\r\n") == b"ALARM:2\r\n"
        started = time.monotonic()
        port.write(b"\x18?")  # inside report_alarm_message's delay: lost, and unanswered
        assert port.read_until(b"\r\n") == b"[MSG:Reset to continue]\r\n"
        assert time.monotonic() - started > 0.3 and emu.ignored_resets == 1
        port.write(b"?G1 X0\n")  # the critical-event loop answers nothing
        port.timeout = 0.3
        assert port.read_until(b"\r\n") == b""
        port.timeout = 3.0
        text = lines_until(port, b"unlock]\r\n", b"\x18")
        # The soft-limited line returns "ok" on its way out, before the banner.
        assert text[:3] == ["ok", "", "Grbl 1.1h ['$' for help]"] and text[3] == "[MSG:'$H'|'$X' to unlock]"
        assert "error:9" in lines_until(port, b"\r\n", b"G1 X0\n")[0]  # locked until $X


def test_a_reset_in_motion_prints_alarm_3_then_the_banner_after_the_delay(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=10, boot_delay=0.2, alarm_delay=3.0, settings=RIG_SETTINGS) as emu, \
            raw_port(emu) as port:
        port.write(b"G1 X60 F1200\n")
        assert port.read_until(b"ok\r\n") == b"ok\r\n"
        time.sleep(0.05)
        port.write(b"\x18")
        assert port.read_until(b"\r\n") == b"ALARM:3\r\n"
        started = time.monotonic()
        assert "Grbl 1.1h" in port.read_until(b"unlock]\r\n").decode()
        assert time.monotonic() - started >= 0.25  # 3 emulated seconds at x10


def test_some_status_queries_go_unanswered(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, status_loss_every=3) as emu, \
            raw_port(emu) as port:
        answered = 0
        for _ in range(6):
            port.write(b"?")
            answered += port.read_until(b">\r\n").endswith(b">\r\n")
        assert answered == 4 and emu.status_requests == 6
