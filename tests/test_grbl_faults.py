"""GRBL 1.1h's fault behaviour, emulated where the driver's recovery depends on
it, and the driver's recovery from each fault, over real pseudo-terminals:
the alarm's delay that throws an early reset away, the leftover "ok" before the
banner, unanswered lines and status queries, and a port that never comes back."""

from __future__ import annotations

import time

import pytest
import serial

from rig.gimbals.base import GimbalError, GimbalGone, GimbalLimits, LimitError
from rig.gimbals.grbl import GrblGimbal
from rig.gimbals.grbl_codes import GrblAlarm
from rig.sim.grbl import GrblEmulator

pytestmark = pytest.mark.timeout(60)

RIG_SETTINGS = {110: 1800, 111: 1200, 120: 60, 121: 40}
HOMING = {**RIG_SETTINGS, 22: 1, 20: 1, 25: 3000, 130: 190, 131: 110}
FAST = dict(banner_timeout=0.5, status_interval=0.02, command_timeout=2.0, move_timeout=10.0)
HOMED = dict(homing=True, homed_position=(94.0, 24.0), limits=GimbalLimits(-100, 100, -90, 30))


def homing_emulator(tmp_path, alarm_delay: float = 0.5, speedup: float = 25, **kwargs) -> GrblEmulator:
    """Switches at pan 95, tilt 25; GRBL's travel is pan -95..95, tilt -85..25 once homed."""
    return GrblEmulator(
        tmp_path / "tty",
        speedup=speedup,
        boot_delay=0.2,
        settings=HOMING,
        alarm_delay=alarm_delay,
        head=(10.0, -20.0),
        limit_switches=(95.0, 25.0),
        **kwargs,
    )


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
    with (
        GrblEmulator(tmp_path / "tty", speedup=10, boot_delay=0.2, alarm_delay=3.0, settings=RIG_SETTINGS) as emu,
        raw_port(emu) as port,
    ):
        port.write(b"G1 X60 F1200\n")
        assert port.read_until(b"ok\r\n") == b"ok\r\n"
        time.sleep(0.05)
        port.write(b"\x18")
        assert port.read_until(b"\r\n") == b"ALARM:3\r\n"
        started = time.monotonic()
        assert "Grbl 1.1h" in port.read_until(b"unlock]\r\n").decode()
        assert time.monotonic() - started >= 0.25  # 3 emulated seconds at x10


def test_some_status_queries_go_unanswered(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, status_loss_every=3) as emu, raw_port(emu) as port:
        port.timeout = 0.2
        answered = 0
        for _ in range(6):
            port.write(b"?")
            answered += port.read_until(b">\r\n").endswith(b">\r\n")
        assert answered == 4 and emu.status_requests == 6


# -- the driver --------------------------------------------------------------------------------------


def test_connect_resets_a_board_left_locked_by_a_limit_alarm(tmp_path):
    with homing_emulator(tmp_path, reset_on_open=False) as emu:
        with raw_port_without_dtr(emu) as port:  # an earlier session ran into GRBL's soft limit
            port.write(b"$H\nG1 X-200 F1000\n")
            assert b"Reset to continue" in port.read_until(b"continue]\r\n")
        with GrblGimbal(emu.port, **{**FAST, **HOMED}) as gimbal:  # '?' unanswered: only a reset gets it out
            assert gimbal.describe()["state"] == "Idle"
        assert emu.resets == 2 and emu.lines.count("$H") == 2  # the driver's reset; re-homed: the reset came up locked


def raw_port_without_dtr(emu: GrblEmulator) -> serial.Serial:
    port = serial.Serial(emu.port, 115200, timeout=3.0)
    port.write(b"\x18")  # the board booted before anyone listened
    assert b"Grbl 1.1h" in port.read_until(b"unlock]\r\n")
    return port


def test_a_soft_limit_alarm_is_reset_after_grbl_asks_for_it_and_the_next_move_runs(tmp_path):
    with homing_emulator(tmp_path, alarm_delay=5.0, speedup=10) as emu:  # GRBL's delay is 0.5 s of wall time
        with GrblGimbal(emu.port, **{**FAST, **HOMED}) as gimbal:
            started = time.monotonic()
            with pytest.raises(GrblAlarm, match="Soft limit") as caught:
                gimbal.move_to(-99, 0)  # inside the site's limits, beyond GRBL's travel
            took = time.monotonic() - started
            assert isinstance(caught.value, LimitError)  # the same target would be refused again
            assert emu.ignored_resets == 0 and took < 2.0  # reset once, after "Reset to continue"
            assert close_to(gimbal.move_to(5, -5), (5, -5))


def test_a_line_grbl_does_not_answer_is_followed_by_a_hold_a_reset_and_a_resync(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, settings=RIG_SETTINGS) as emu:
        with GrblGimbal(emu.port, **FAST) as gimbal:
            gimbal.move_to(10, 5)
            resets = emu.resets
            with pytest.raises(GimbalError, match="did not answer 'G4 P30'.*reset and re-synced"):
                gimbal.stream(["G4 P30", "G1 X20 F600"], timeout=0.3)  # a dwell GRBL answers only after 30 s
            assert emu.resets == resets + 1 and "G1X20F600" not in emu.lines  # its RX buffer was emptied
            # The aborted dwell's leftover "ok" is not taken for the next line's answer.
            assert close_to(gimbal.move_to(-5, 2), (-5, 2)) and close_to(emu.head(), (-5, 2))


def test_an_unanswered_status_query_is_asked_again(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, settings=RIG_SETTINGS, status_loss_every=4) as emu:
        with GrblGimbal(emu.port, **FAST) as gimbal:
            for target in [(10, 5), (-10, -5), (0, 0)]:
                assert close_to(gimbal.move_to(*target), target)
        assert emu.status_requests > len(emu.status_queries) >= 4  # some were lost, every move finished


def test_a_port_that_never_comes_back_raises_gimbal_gone_and_the_next_command_tries_once_more(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, settings=RIG_SETTINGS) as emu:
        with GrblGimbal(emu.port, **FAST, reconnect_timeout=0.5) as gimbal:
            emu.unplug()
            for _ in range(2):  # the second try reconnects again: no AttributeError on a closed port
                started = time.monotonic()
                with pytest.raises(GimbalGone, match="did not come back within"):
                    gimbal.move_to(5, 5)
                assert time.monotonic() - started < 2.0
            emu.plug_in()
            assert close_to(gimbal.move_to(5, 5), (5, 5))


def close_to(a, b, tolerance=0.06) -> bool:
    return all(abs(x - y) <= tolerance for x, y in zip(a, b))
