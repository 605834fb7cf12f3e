"""The project's gimbal sketch, for real: firmware/gimbal/gimbal.ino compiled with
avr-gcc, run under simavr by firmware/harness/simavr_pty.c, and driven by
rig.gimbals.sketch.SketchGimbal with pyserial over a real pseudo-terminal.

The harness watches the step/dir/enable pins and reports each finished motion,
so the tests check what the motors did, not only what the sketch says.
"""

from __future__ import annotations

import hashlib
import os
import queue
import select
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from rig.gimbals.base import GimbalError, GimbalGone, GimbalLimits, LimitError, StepSize
from rig.gimbals.serial_link import PortUnavailable
from rig.gimbals.sketch import MotionProfile, SketchError, SketchGimbal, SketchLink

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
BUILD_INPUTS = ("Makefile", "gimbal/gimbal.ino", "harness/simavr_pty.c")

# What each Debian package provides that the build needs.
REQUIRED_PACKAGES = {
    "gcc-avr": lambda: shutil.which("avr-g++"),
    "avr-libc": lambda: Path("/usr/lib/avr/include/avr/io.h").exists(),
    "arduino-core-avr": lambda: Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h").exists(),
    "libsimavr-dev": lambda: Path("/usr/include/simavr/sim_avr.h").exists(),
    "libelf-dev": lambda: Path("/usr/include/libelf.h").exists(),
    "pkg-config": lambda: shutil.which("pkg-config"),
    "gcc": lambda: shutil.which("cc"),
    "make": lambda: shutil.which("make"),
}

STEPS = StepSize()  # the thesis rig: 0.107° pan, 0.057° tilt per step
LIMITS = GimbalLimits()  # pan ±90°, tilt -80..20°
FAST = MotionProfile(pan_speed=2000, tilt_speed=2000, pan_accel=8000, tilt_accel=8000)


def missing_packages() -> list[str]:
    return [package for package, present in REQUIRED_PACKAGES.items() if not present()]


@pytest.fixture(scope="session")
def build() -> Path:
    """The sketch's ELF and the harness, built once per version of their sources."""
    missing = missing_packages()
    if missing:
        pytest.skip(
            f"the sketch tests need the Debian packages {' '.join(missing)}: run "
            f"scripts/install-system-deps.sh as root (or apt-get install {' '.join(missing)})"
        )
    digest = hashlib.sha256(b"".join((FIRMWARE / name).read_bytes() for name in BUILD_INPUTS)).hexdigest()
    out = FIRMWARE / "build" / f"sim-{digest[:16]}"
    if not ((out / "gimbal.elf").exists() and (out / "simavr_pty").exists()):
        tmp = out.with_name(f".tmp-{digest[:16]}-{os.getpid()}")
        result = subprocess.run(
            ["make", "-C", str(FIRMWARE), f"BUILD={tmp}", "firmware", "harness"], capture_output=True, text=True
        )
        if result.returncode != 0:
            pytest.fail(f"building the sketch and harness failed:\n{result.stdout}\n{result.stderr}")
        try:
            tmp.rename(out)  # atomic: a parallel run sees either nothing or a whole build
        except OSError:
            shutil.rmtree(tmp)
    return out


class SimBoard:
    """The sketch under simavr: a serial port at ``port`` and the harness's event lines."""

    def __init__(self, build_dir: Path, link: Path, *options: str):
        self.port = str(link)
        self._process = subprocess.Popen(
            [str(build_dir / "simavr_pty"), "--link", self.port, *options, str(build_dir / "gimbal.elf")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._events: queue.Queue[list[str]] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        self.next_event("PTY")

    def _pump(self) -> None:
        for line in self._process.stdout:
            self._events.put(line.split())

    def next_event(self, kind: str, timeout: float = 10.0) -> dict[str, str]:
        """The next event line of this kind, as {key: value}."""
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                fields = self._events.get(timeout=remaining)
            except queue.Empty:
                break
            if fields and fields[0] == kind:
                return dict(f.split("=", 1) if "=" in f else ("value", f) for f in fields[1:])
        raise AssertionError(
            f"no {kind} event from the harness within {timeout} s "
            f"(exit code {self._process.poll()}, stderr: {self._stderr()})"
        )

    def motion(self, timeout: float = 10.0) -> dict[str, int]:
        return {k: int(v) for k, v in self.next_event("MOTION", timeout).items()}

    def assert_no_motion(self, wait: float) -> None:
        with pytest.raises(AssertionError):
            self.next_event("MOTION", timeout=wait)

    def replug(self) -> None:
        """Emulate pulling and replugging the USB cable."""
        self._process.send_signal(signal.SIGUSR1)
        self.next_event("REPLUG")

    def _stderr(self) -> str:
        return self._process.stderr.read() if self._process.poll() is not None else "(running)"

    def close(self) -> None:
        self._process.terminate()
        self._process.wait(timeout=5)


@pytest.fixture
def board(build, tmp_path):
    sim = SimBoard(build, tmp_path / "ttyGIMBAL")
    yield sim
    sim.close()


@pytest.fixture
def gimbal(board):
    g = SketchGimbal(board.port, LIMITS, STEPS, profile=FAST)
    yield g
    g.close()


def trapezoid_seconds(steps: int, speed: float, accel: float) -> float:
    """Rest-to-rest time under a speed and acceleration limit (the physics, written out here)."""
    if steps * accel >= speed * speed:
        return steps / speed + speed / accel
    return 2.0 * (steps / accel) ** 0.5


# ---- the real sketch ----------------------------------------------------------


def test_connects_after_the_reset_and_reports_the_banner(gimbal):
    info = gimbal.describe()
    assert info["backend"] == "SketchGimbal"
    assert info["firmware"] == "1.0"
    assert info["position_source"] == "power-on"  # fresh EEPROM: counted from where it stands
    assert info["state"] == "done"
    assert (info["pan"], info["tilt"]) == (0.0, 0.0)


def test_moves_are_acceleration_limited_and_the_motors_get_exactly_the_steps(board, gimbal):
    started = time.monotonic()
    pan, tilt = gimbal.move_to(89.9, -10.0)  # long pan move reaches top speed; tilt does not
    wall = time.monotonic() - started
    pan_steps, tilt_steps = round(89.9 / STEPS.pan), round(-10.0 / STEPS.tilt)
    assert (pan, tilt) == pytest.approx((pan_steps * STEPS.pan, tilt_steps * STEPS.tilt))
    m = board.motion()
    # The pins, counted by the harness, agree with the target and the sketch's position.
    assert (m["pan_pos"], m["tilt_pos"]) == (pan_steps, tilt_steps)
    assert (m["pan_pulses"], m["tilt_pulses"]) == (abs(pan_steps), abs(tilt_steps))
    assert m["violations"] == 0 and m["enabled"] == 1
    # Never faster than the top speed; starting from rest is much slower than that.
    top_interval_us = 1e6 / FAST.pan_speed
    assert m["pan_min_us"] >= 0.97 * top_interval_us
    assert m["pan_first_us"] > 5 * top_interval_us
    # Simulated duration follows the trapezoid of the longer (pan) move.
    simulated = (m["t1_us"] - m["t0_us"]) / 1e6
    expected = trapezoid_seconds(abs(pan_steps), FAST.pan_speed, FAST.pan_accel)
    assert simulated == pytest.approx(expected, rel=0.08)
    assert wall >= simulated  # the harness runs in real time, as the board would


def test_a_short_move_peaks_where_the_acceleration_limit_says(board, gimbal):
    steps = 100  # too short to reach top speed: accelerate half way, then brake
    gimbal.move_to(steps * STEPS.pan, 0.0)
    m = board.motion()
    assert m["pan_pulses"] == steps and m["tilt_pulses"] == 0
    # Peak speed after steps/2 at the acceleration limit: v = sqrt(accel * steps).
    peak_interval_us = 1e6 / (FAST.pan_accel * steps) ** 0.5
    assert m["pan_min_us"] == pytest.approx(peak_interval_us, rel=0.05)
    # A stepper profile starts at its first-step speed and stops from its
    # last-step speed instead of from and to zero, so it beats the continuous
    # triangle time a little, never by much.
    simulated = (m["t1_us"] - m["t0_us"]) / 1e6
    continuous = trapezoid_seconds(steps, FAST.pan_speed, FAST.pan_accel)
    assert 0.8 * continuous <= simulated <= 1.02 * continuous


def test_position_survives_reopening_the_port(board, gimbal):
    reached = gimbal.move_to(-20.0, 5.0)
    gimbal.close()
    with SketchGimbal(board.port, LIMITS, STEPS, profile=FAST) as again:
        board.next_event("RESET")
        assert again.describe()["position_source"] == "restored"
        assert again.position() == pytest.approx(reached)


def test_zero_declares_the_current_position_the_origin_and_keeps_it(board, gimbal):
    gimbal.move_to(5.35, 2.85)
    gimbal.zero()
    assert gimbal.position() == (0.0, 0.0)
    gimbal.close()
    with SketchGimbal(board.port, LIMITS, STEPS, profile=FAST) as again:
        assert again.describe()["position_source"] == "restored"
        assert again.position() == (0.0, 0.0)


def test_the_saved_position_survives_the_eeprom_ring_wrapping_around(board):
    link = SketchLink(board.port)
    for _ in range(70):  # each Z appends a record: more than the ring's 64 slots
        link.request("Z")
    link.request("M 3 -2")
    while link.request("S").startswith("busy"):
        time.sleep(0.02)
    link.close()
    again = SketchLink(board.port)
    try:
        assert again.position_restored
        assert again.request("P") == "3 -2"
    finally:
        again.close()


def test_site_limits_beyond_what_the_firmware_accepts_are_refused_on_connect(board):
    huge = GimbalLimits(pan_min=-20000.0, pan_max=20000.0)  # > 100000 steps of 0.107°
    with pytest.raises(GimbalError, match="check the gimbal limits and motion settings of the site"):
        SketchGimbal(board.port, huge, STEPS)


def test_motion_settings_the_sketch_would_refuse_are_caught_before_connecting():
    with pytest.raises(ValueError, match="pan_speed = 9000: the sketch accepts whole numbers from 1 to 4000"):
        MotionProfile(pan_speed=9000)


def test_a_move_beyond_the_limits_is_refused_before_anything_moves(board, gimbal):
    with pytest.raises(LimitError, match="outside the soft limits"):
        gimbal.move_to(120.0, 0.0)
    board.assert_no_motion(wait=0.3)
    assert gimbal.position() == (0.0, 0.0)


def test_the_sketch_itself_rejects_bad_lines_with_numbered_errors(board):
    link = SketchLink(board.port)
    try:
        assert link.banner.startswith("selfcam-gimbal 1.0")
        assert link.request("L -10 10 -20 20") == ""
        with pytest.raises(LimitError, match="pan 11 outside -10..10"):
            link.request("M 11 0")
        failures = {"M 1": 2, "M 1 x": 2, "Q": 1, "P 3": 2, "V 0 100": 3, "X" * 60: 5}
        for line, code in failures.items():
            with pytest.raises(GimbalError) as caught:
                link.request(line)
            assert getattr(caught.value, "code", 3) == code, line
        assert "limits=-10,10,-20,20" in link.request("I")
    finally:
        link.close()
    board.assert_no_motion(wait=0.2)


def test_a_move_that_overruns_its_timeout_is_stopped_with_deceleration(board, gimbal):
    gimbal._move_to(89.9, 0.0)
    with pytest.raises(GimbalError, match="did not finish its move within 0.2 s; it was told to stop"):
        gimbal.wait_until_idle(timeout=0.2)
    m = board.motion()
    assert 0 < m["pan_pos"] < round(89.9 / STEPS.pan)  # stopped short of the target
    assert gimbal.describe()["state"] == "done"
    assert gimbal.position()[0] == pytest.approx(m["pan_pos"] * STEPS.pan)


def test_a_lost_link_is_recovered_and_the_position_reread(board, gimbal):
    reached = gimbal.move_to(15.0, -5.0)
    board.motion()
    board.replug()
    assert gimbal.position() == pytest.approx(reached)  # reconnected under the hood
    board.next_event("RESET")
    assert gimbal.move_to(0.0, 0.0) == (0.0, 0.0)


def test_the_lamp_output_follows_its_command_and_comes_back_after_a_replug(board, gimbal):
    """CoolEn (A3) drives the lamp's relay: `O 1` / `O 0`, low after every reset;
    the driver switches it back on when it reconnects to a lamp that was on."""
    assert board.next_event("LAMP")["on"] == "0", "setup() drives it low at power-up"
    gimbal.switch_lamp(True)
    assert board.next_event("LAMP")["on"] == "1"
    board.replug()
    gimbal.position()  # reconnected under the hood: the board was reset
    assert board.next_event("LAMP")["on"] == "0", "the reset switched the lamp off"
    assert board.next_event("LAMP")["on"] == "1", "and the driver switched it back on"
    gimbal.switch_lamp(False)
    assert board.next_event("LAMP")["on"] == "0"


def test_a_reset_in_mid_move_is_reported_and_leaves_the_motors_stopped(board, gimbal):
    gimbal._move_to(89.9, 0.0)
    time.sleep(0.2)
    board.replug()
    with pytest.raises(GimbalError, match="came back without its position"):
        gimbal.wait_until_idle()
    m = board.motion()
    assert 0 < m["pan_pos"] < round(89.9 / STEPS.pan)
    board.assert_no_motion(wait=0.3)


def test_a_board_unplugged_for_good_raises_gimbal_gone_and_the_next_command_tries_once_more(build, tmp_path):
    sim = SimBoard(build, tmp_path / "ttyGONE")
    with SketchGimbal(sim.port, LIMITS, STEPS, profile=FAST, reconnect_timeout=0.5) as g:
        g.move_to(5.0, 0.0)
        sim.close()  # the board and its port are gone
        for _ in range(2):  # the second command reconnects again rather than giving up on the object
            started = time.monotonic()
            with pytest.raises(GimbalGone, match="did not come back within 0.5 s"):
                g.move_to(6.0, 0.0)
            assert time.monotonic() - started < 3.0


def test_a_board_that_does_not_reset_on_open_is_asked_who_it_is(build, tmp_path):
    sim = SimBoard(build, tmp_path / "ttyNODTR", "--no-dtr")
    try:
        with SketchGimbal(sim.port, LIMITS, STEPS, profile=FAST, banner_timeout=0.3) as g:
            assert g.describe()["firmware"] == "1.0"
            assert g.move_to(1.07, 0.57) == pytest.approx((1.07, 0.57))
    finally:
        sim.close()


# ---- ports that are not the sketch -------------------------------------------


def open_descriptors() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


class FakeDevice:
    """A pseudo-terminal whose other end says ``chatter`` every 20 ms (or nothing)."""

    def __init__(self, chatter: bytes = b""):
        self.master, self._slave = os.openpty()
        self.port = os.ttyname(self._slave)
        self._chatter = chatter
        self._stop = threading.Event()
        threading.Thread(target=self._talk, daemon=True).start()

    def _talk(self) -> None:
        while not self._stop.wait(0.02):
            if self._chatter:
                os.write(self.master, self._chatter)
            if select.select([self.master], [], [], 0)[0]:
                os.read(self.master, 1024)  # swallow what the host sends

    def close(self) -> None:
        self._stop.set()
        time.sleep(0.05)
        os.close(self._slave)
        os.close(self.master)


class BannerCutByTheOpen(FakeDevice):
    """A board without DTR reset whose power-on banner was printed while the
    host opened the port: the open's input flush ate its start, so the host
    reads only its tail, then the board answers 'I' as the sketch does."""

    def _talk(self) -> None:
        time.sleep(0.1)  # the host has opened the port by now, and waits for a banner
        os.write(self.master, b"power-on\r\n")
        while not self._stop.wait(0.01):
            if select.select([self.master], [], [], 0)[0] and b"I\n" in os.read(self.master, 1024):
                os.write(
                    self.master,
                    b"ok selfcam-gimbal 1.0 speed=2000,2000 accel=8000,8000 "
                    b"limits=-841,841,-1404,351 position=power-on\r\n",
                )


def test_a_banner_cut_by_the_open_is_not_taken_for_another_device():
    device = BannerCutByTheOpen()
    try:
        link = SketchLink(device.port, banner_timeout=0.3)
        assert link.banner.startswith("selfcam-gimbal 1.0") and not link.position_restored
        link.close()
    finally:
        device.close()


@pytest.mark.parametrize(
    "chatter, hint",
    [
        (b"Grbl 1.1h ['$' for help]\r\n", 'gimbal.backend = "grbl"'),
        (b"\x00\xfe\x13 T=23.5C\r\n", "flash firmware/gimbal/gimbal.ino"),
    ],
)
def test_a_device_that_is_not_the_sketch_is_named_as_such(chatter, hint):
    device = FakeDevice(chatter)
    try:
        fds = open_descriptors()
        with pytest.raises(GimbalError, match="is not a selfcam gimbal sketch") as caught:
            SketchGimbal(device.port, LIMITS, STEPS, banner_timeout=1.0)
        assert hint in str(caught.value)
        # The port was released: no descriptor is left that was not open before
        # (one open before may close meanwhile, when an earlier test's pipes are collected).
        assert not open_descriptors() - fds
    finally:
        device.close()


def test_a_silent_device_times_out_with_advice():
    device = FakeDevice()
    try:
        fds = open_descriptors()
        started = time.monotonic()
        with pytest.raises(GimbalError, match=r"no banner from the gimbal within 0.3 s and no answer to 'I'") as caught:
            SketchGimbal(device.port, LIMITS, STEPS, banner_timeout=0.3, reply_timeout=0.3)
        assert time.monotonic() - started < 2.0
        assert "reset button" in str(caught.value)
        assert not open_descriptors() - fds
    finally:
        device.close()


def test_a_wrong_port_says_how_to_find_the_right_one(tmp_path):
    with pytest.raises(PortUnavailable, match="cannot open the gimbal port") as caught:
        SketchGimbal(str(tmp_path / "ttyACM9"), LIMITS, STEPS)
    assert "/dev/serial/by-id" in str(caught.value)
    assert not isinstance(caught.value, SketchError)
