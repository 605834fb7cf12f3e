"""The GRBL 1.1 gimbal over real pseudo-terminals: pyserial on the host side, the
GRBL emulator on the master side (its clock sped up so motion takes milliseconds)."""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
import tty

import pytest
import serial

from rig.gimbals.base import GimbalError, GimbalLimits, LimitError, StepSize
from rig.gimbals.grbl import GrblGimbal
from rig.gimbals.grbl_codes import GRBL_ALARMS, GRBL_ERRORS, GrblAlarm, GrblError
from rig.gimbals.grbl_status import parse_status
from rig.sim.grbl import GrblEmulator
from validation.problems import BadInput

pytestmark = pytest.mark.timeout(60)

RIG_SETTINGS = {110: 1800, 111: 1200, 120: 60, 121: 40}  # deg/min and deg/s^2, as docs/grbl.md suggests
FAST = dict(banner_timeout=0.5, status_interval=0.02, command_timeout=2.0, move_timeout=10.0)


@pytest.fixture
def emulator(tmp_path):
    with GrblEmulator(tmp_path / "ttyGRBL", speedup=25, boot_delay=0.5, settings=RIG_SETTINGS) as emu:
        yield emu


def connect(emu: GrblEmulator, **kwargs) -> GrblGimbal:
    return GrblGimbal(emu.port, **{**FAST, **kwargs})


def raw_port(emu: GrblEmulator) -> serial.Serial:
    """A bare pyserial connection that has seen the banner."""
    port = serial.Serial(emu.port, 115200, timeout=0.5)
    assert b"Grbl 1.1h ['$' for help]" in port.read_until(b"help]\r\n")
    return port


def ask(port: serial.Serial, data: bytes, until: bytes = b"ok\r\n") -> str:
    port.write(data)
    return port.read_until(until).decode()


def close_to(a, b, tolerance=0.06) -> bool:
    return all(abs(x - y) <= tolerance for x, y in zip(a, b))


# -- the emulator is GRBL 1.1 -------------------------------------------------------------------------


def test_opening_the_port_resets_the_board_and_prints_the_banner(emulator):
    with raw_port(emulator) as port:
        assert ask(port, b"?", b">\r\n").startswith("<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>")
    assert emulator.resets == 1
    with raw_port(emulator):  # every open is a DTR reset
        assert emulator.resets == 2


def test_emulator_answers_lines_the_way_grbl_does(emulator):
    with raw_port(emulator) as port:
        assert ask(port, b"G1 X1 F100\r\n") == "ok\r\n"
        assert port.read_until(b"ok\r\n") == b"ok\r\n"  # CR and LF each end a line
        assert ask(port, b"G1 X1 Y1 Y2\n", b"\r\n") == "error:25\r\n"
        assert ask(port, b"G0 G1 X1\n", b"\r\n") == "error:21\r\n"
        assert ask(port, b"X" + b"1" * 90 + b"\n", b"\r\n") == "error:11\r\n"
        assert ask(port, b"$101=1\n", b"\r\n") == "error:8\r\n"  # still moving: settings need Idle
        assert ask(port, b"G4 P0\n") == "ok\r\n"  # answered once the move is done
        assert ask(port, b"$101=-1\n", b"\r\n") == "error:4\r\n"
        assert ask(port, b"$20=1\n", b"\r\n") == "error:10\r\n"  # soft limits need homing
        assert ask(port, b"g1 x2 (a comment) y3 ; more\n") == "ok\r\n"
        assert ask(port, b"$I\n") == "[VER:1.1h.20190830:]\r\n[OPT:V,15,128]\r\nok\r\n"


def test_status_reports_send_wco_then_overrides_and_buffer_state(emulator):
    with raw_port(emulator) as port:
        ask(port, b"$10=3\n")  # MPos and buffer state
        reports = [ask(port, b"?", b">\r\n").strip() for _ in range(3)]
    assert "WCO:" in reports[0] and "Ov:" not in reports[0]
    assert "Ov:100,100,100" in reports[1] and "WCO:" not in reports[1]
    status = parse_status(reports[2])
    assert (status.state, status.planner_free, status.rx_free) == ("Idle", 15, 128)


def test_motion_takes_the_trapezoid_time(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=5, boot_delay=0.2, settings=RIG_SETTINGS) as emu, raw_port(emu) as port:
        started = time.monotonic()
        ask(port, b"G1 X30 Y-20 F1200\n")
        while "Idle" not in ask(port, b"?", b">\r\n"):
            time.sleep(0.005)
        elapsed = (time.monotonic() - started) * emu.speedup
    # Along the path: 20 deg/s (F1200), both axes' limits scale to 72 deg/s^2 on this diagonal.
    length, speed = math.hypot(30, 20), 20.0
    accel = min(60 / (30 / length), 40 / (20 / length))
    expected = length / speed + speed / accel
    assert expected * 0.95 <= elapsed <= expected * 1.25


def test_feed_hold_decelerates_then_resumes(emulator):
    with raw_port(emulator) as port:
        ask(port, b"G1 X60 F1200\n")
        time.sleep(0.05)
        port.write(b"!")
        states = {ask(port, b"?", b">\r\n").split("|")[0] for _ in range(3)}
        time.sleep(0.1)
        held = parse_status(ask(port, b"?", b">\r\n").strip())
        assert states & {"<Hold:1", "<Hold:0"} and (held.state, held.substate) == ("Hold", 0)
        port.write(b"~")
        while "Idle" not in ask(port, b"?", b">\r\n"):
            time.sleep(0.01)
    assert close_to(emulator.head(), (60, 0), 0.11)


def test_soft_reset_in_motion_raises_alarm_3(emulator):
    with raw_port(emulator) as port:
        ask(port, b"G1 X60 F1200\n")
        time.sleep(0.05)
        port.write(b"\x18")
        text = port.read_until(b"unlock]\r\n").decode()
        assert text.startswith("ALARM:3\r\n") and "Grbl 1.1h" in text
        assert ask(port, b"G1 X0\n", b"\r\n") == "error:9\r\n"  # locked until $X or $H
        assert ask(port, b"$X\n") == "[MSG:Caution: Unlocked]\r\nok\r\n"


def test_rx_buffer_overflow_drops_bytes_unless_the_host_counts_characters(tmp_path):
    lines = ["G4 P0.5"] + [f"G1 X{i} F6000" for i in range(1, 41)]
    with GrblEmulator(tmp_path / "a", speedup=25, boot_delay=0.2, settings=RIG_SETTINGS) as emu, raw_port(emu) as port:
        port.write("".join(line + "\n" for line in lines).encode())  # all at once: GRBL is dwelling
        time.sleep(0.3)
        assert emu.dropped_bytes > 0 and len(emu.lines) < len(lines)
    with GrblEmulator(tmp_path / "b", speedup=25, boot_delay=0.2, settings=RIG_SETTINGS) as emu:
        gimbal = connect(emu)
        sent_before = len(emu.lines)
        gimbal.stream(lines)
        assert emu.dropped_bytes == 0
        assert emu.lines[sent_before:] == [line.replace(" ", "") for line in lines]
        gimbal.close()


# -- the driver -------------------------------------------------------------------------------------


def test_connect_waits_for_the_banner_and_sets_steps_per_degree(emulator):
    with connect(emulator) as gimbal:
        assert gimbal.version == "1.1h"
        assert emulator.settings[100] == pytest.approx(1 / 0.107, abs=1e-3)
        assert emulator.settings[101] == pytest.approx(1 / 0.057, abs=1e-3)
        described = gimbal.describe()
        assert described["state"] == "Idle" and described["settings"]["$110"] == 1800


def test_connect_without_dtr_asks_grbl_instead_of_resetting_it(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, reset_on_open=False) as emu:
        time.sleep(0.05)  # the board booted long ago; its banner went nowhere
        started = time.monotonic()
        with GrblGimbal(emu.port, status_interval=0.02) as gimbal:  # the default banner_timeout of 3 s
            took = time.monotonic() - started
            assert gimbal.version == "1.1h"
        assert emu.resets == 0 and "$I" in emu.lines  # '?' answered, then the build info: no reset needed
        assert took < 1.0  # it waited 3 s for a banner, then reset, before


def test_move_reaches_the_quantised_target(emulator):
    with connect(emulator, steps=StepSize(0.107, 0.057)) as gimbal:
        reached = gimbal.move_to(10.0, -5.0)
        assert close_to(reached, StepSize(0.107, 0.057).quantise(10.0, -5.0), 0.002)
        assert close_to(emulator.head(), reached, 0.002)
        assert emulator.lines[-1].startswith("G1X10.000Y-5.000F1200.0")


def test_status_is_polled_at_5_hz_at_most(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=2, boot_delay=0.2, settings=RIG_SETTINGS) as emu:
        with GrblGimbal(emu.port, banner_timeout=0.5) as gimbal:  # the default interval
            first = len(emu.status_queries)
            gimbal.move_to(15, 0)
        gaps = [b - a for a, b in zip(emu.status_queries[first:], emu.status_queries[first + 1 :])]
    assert gaps and min(gaps) >= 0.19


def test_grbl_errors_carry_grbl_meaning(emulator):
    with connect(emulator) as gimbal:
        with pytest.raises(GrblError) as caught:
            gimbal.stream(["G1 X1 Y1 Y2"])
        assert caught.value.code == 25
        assert "Repeated g-code word found in block" in str(caught.value)
        assert gimbal.move_to(1, 1)  # still usable


def test_code_tables_match_grbl_1_1():
    assert sorted(GRBL_ERRORS) == [*range(1, 18), *range(20, 39)]
    assert sorted(GRBL_ALARMS) == list(range(1, 10))
    assert "Soft limit" in str(GrblAlarm(2)) and "retained" in str(GrblAlarm(2))


def test_a_move_beyond_the_site_limits_never_reaches_grbl(emulator):
    with connect(emulator, limits=GimbalLimits(-45, 45, -30, 10)) as gimbal:
        sent = len(emulator.lines)
        with pytest.raises(LimitError, match="outside the soft limits"):
            gimbal.move_to(50, 0)
        assert len(emulator.lines) == sent


def test_timeout_stops_the_head_without_losing_position(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=1, boot_delay=0.2, settings=RIG_SETTINGS) as emu:
        with connect(emu, move_timeout=0.3) as gimbal:
            with pytest.raises(GimbalError, match="feed hold and a soft reset"):
                gimbal.move_to(60, 0)
            stopped = emu.head()
            time.sleep(0.1)
            assert emu.head() == stopped and 0 < stopped[0] < 60  # stopped part way, and stays
            assert "ALARM:3" not in "".join(emu.lines)
            assert close_to(gimbal.position(), stopped, 0.06)  # the hold kept GRBL's count
            gimbal.move_timeout = 10.0
            assert close_to(gimbal.move_to(0, 0), (0, 0))


def homing_emulator(tmp_path, settings: dict[int, float] | None = None) -> GrblEmulator:
    grbl = {**RIG_SETTINGS, 22: 1, 25: 3000, 130: 190, 131: 110, **(settings or {})}
    return GrblEmulator(
        tmp_path / "tty", speedup=25, boot_delay=0.2, settings=grbl, head=(10.0, -20.0), limit_switches=(95.0, 25.0)
    )


def test_homing_finds_the_switches_and_declares_the_pose(tmp_path):
    with homing_emulator(tmp_path) as emu:
        with connect(emu, homing=True, homed_position=(94.0, 24.0)) as gimbal:
            assert close_to(emu.head(), (94, 24), 0.01)  # the pull-off leaves it 1 deg short of each switch
            assert close_to(gimbal.position(), (94, 24))
            gimbal.move_to(0, 0)
            assert close_to(emu.head(), (0, 0))


def test_grbl_soft_limit_alarm_is_reported_and_unlocked(tmp_path):
    with homing_emulator(tmp_path, {20: 1}) as emu:
        with connect(emu, homing=True, homed_position=(94.0, 24.0), limits=GimbalLimits(-100, 100, -90, 30)) as g:
            with pytest.raises(GrblAlarm, match="Soft limit") as caught:
                g.move_to(-99, 0)  # inside the site's limits, beyond GRBL's 190 deg of travel
            assert caught.value.code == 2 and "$130/$131" in str(caught.value)
            assert close_to(g.move_to(0, 0), (0, 0))


def test_hard_limit_alarm_is_reported_and_the_rig_rehomed(tmp_path):
    with homing_emulator(tmp_path, {21: 1}) as emu:
        with connect(emu, homing=True, homed_position=(94.0, 24.0), limits=GimbalLimits(-100, 100, -90, 30)) as g:
            with pytest.raises(GrblAlarm, match="Hard limit") as caught:
                g.move_to(99, 0)  # the pan switch sits at 95 deg
            assert caught.value.code == 1 and "check that nothing blocks the head" in str(caught.value)
            assert emu.lines.count("$H") == 2  # position likely lost: homed again
            assert close_to(g.move_to(0, 0), (0, 0)) and close_to(emu.head(), (0, 0))


def test_homing_without_switches_fails_with_grbl_advice(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=200, boot_delay=0.2, settings={22: 1, 25: 3000}) as emu:
        with pytest.raises(GrblAlarm, match="Could not find limit switch") as caught:
            connect(emu, homing=True)
        assert caught.value.code == 9


def test_homing_asked_for_but_disabled_in_grbl_is_bad_input(emulator):
    with pytest.raises(BadInput, match=r"\$22=1"):
        connect(emulator, homing=True, settings={22: 0})
    with raw_port(emulator) as port:  # the emulated board is locked only when $22=1
        assert "Idle" in ask(port, b"?", b">\r\n")


# -- bad ports ----------------------------------------------------------------------------------------


def test_missing_port_is_bad_input(tmp_path):
    with pytest.raises(BadInput, match="no such serial port") as caught:
        GrblGimbal(str(tmp_path / "ttyACM9"))
    assert caught.value.problems[0].key == "port"


def test_a_file_is_not_a_serial_port(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("hello")
    with pytest.raises(BadInput, match="cannot open the port"):
        GrblGimbal(str(path))


class Chatter:
    """A pty whose other end says ``text`` every 20 ms: a device that is not GRBL 1.1."""

    def __init__(self, text: bytes):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._talk, args=(text,), daemon=True)
        self._thread.start()

    def _talk(self, text: bytes) -> None:
        while not self._stop.wait(0.02):
            with contextlib.suppress(BlockingIOError):
                os.write(self.master, text)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        os.close(self.master)
        os.close(self._slave)


@pytest.mark.parametrize(
    "text, message",
    [
        (b"", "no GRBL banner"),
        (b"gimbal sketch v1 ready\r\n", "not GRBL 1.1 at 115200 baud"),
        (b"\r\nGrbl 0.9j ['$' for help]\r\n", "found Grbl 0.9j"),
        (b"selfcam-gimbal 1.0\r\n", 'set gimbal.backend = "sketch"'),
    ],
)
def test_a_port_that_is_not_grbl_1_1_is_bad_input(text, message):
    device = Chatter(text)
    try:
        with pytest.raises(BadInput, match=message):
            GrblGimbal(device.port, banner_timeout=0.2)
    finally:
        device.close()


# -- a USB disconnect ---------------------------------------------------------------------------------


def replug_after(emu: GrblEmulator, seconds: float) -> threading.Timer:
    timer = threading.Timer(seconds, emu.plug_in)
    timer.start()
    return timer


def test_unplugged_uno_is_reconnected_and_its_pose_restored(emulator):
    with connect(emulator) as gimbal:
        gimbal.move_to(10, -5)
        emulator.unplug(power_loss=True)  # the USB-powered Uno goes dark and forgets its count
        assert not os.path.exists(emulator.port)
        replug_after(emulator, 0.3).join()
        reached = gimbal.move_to(20, 5)
        assert close_to(reached, (20, 5))
        assert close_to(emulator.head(), (20, 5))  # the physical head went where it was sent


def test_reconnect_after_unplug_without_power_loss_keeps_grbl_position(tmp_path):
    with GrblEmulator(tmp_path / "tty", speedup=25, boot_delay=0.2, reset_on_open=False) as emu:
        with connect(emu) as gimbal:
            gimbal.move_to(-15, 8)
            emu.unplug(power_loss=False)  # an externally powered board behind a USB adapter
            replug_after(emu, 0.2)
            executed = len(emu.lines)
            assert close_to(gimbal.move_to(-5, 3), (-5, 3))
            assert not any(line.startswith("G10") for line in emu.lines[executed:])  # GRBL kept its count
            assert close_to(emu.machine_position(), (-5, 3)) and close_to(emu.head(), (-5, 3))


def test_a_port_that_never_comes_back_is_a_clear_error(emulator):
    with connect(emulator, reconnect_timeout=0.5) as gimbal:
        emulator.unplug()
        with pytest.raises(GimbalError, match="did not come back within"):
            gimbal.move_to(5, 5)
