"""The flywheel as the service runs it: after a night, ``selfcam flywheel``
in a child process of its own, which must be done before the next night.

The fine-tune runs in a child process so that the service can always end it:
at its deadline (``[flywheel] margin_minutes`` before the next night's fire
time), when a night wants the rig, or when the service stops, the child gets
SIGTERM (it stops after its current step and leaves the model in use as it
was), and SIGKILL if it has not exited ``KILL_AFTER_S`` later. Promotion is
one atomic rename of the registry, so even a killed child leaves the model in
use untouched. The child takes the rig lock itself, as every command that may
slow a night does, so it never overlaps a night.
"""

from __future__ import annotations

import datetime as dt
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

FLYWHEEL_LOG = "flywheel.log"
KILL_AFTER_S = 60.0  # a child that ignores SIGTERM this long is killed
STOPPED_EXIT = 3  # `selfcam flywheel`'s exit status when it was asked to stop


@dataclass(frozen=True)
class FlywheelRun:
    """How one flywheel child ended."""

    returncode: int | None  # None: it was never started
    stopped: str = ""  # why the service ended it: "deadline", "night", "service"; "" when it finished
    killed: bool = False  # it ignored SIGTERM and was killed
    seconds: float = 0.0

    def describe(self) -> str:
        if self.returncode is None:
            return "not run"
        if self.stopped:
            how = "killed" if self.killed else "stopped"
            return f"{how} ({self.stopped}) after {self.seconds:.0f} s; the model in use is unchanged"
        return {0: "finished", 2: "bad input (see the flywheel log)", STOPPED_EXIT: "stopped"}.get(
            self.returncode, f"failed (exit {self.returncode}; see the flywheel log)"
        ) + f" after {self.seconds:.0f} s"


def flywheel_deadline(next_night: dt.datetime, margin_minutes: float) -> dt.datetime:
    """When the flywheel must have stopped: ``margin_minutes`` before the next night."""
    return next_night - dt.timedelta(minutes=margin_minutes)


def flywheel_command(site_path: Path, next_night: dt.datetime) -> list[str]:
    """The child: it plans its own fine-tune to end the site's margin before ``next_night``."""
    return [
        sys.executable,
        "-m",
        "scheduler.cli",
        "flywheel",
        "--site",
        str(site_path),
        "--until",
        next_night.isoformat(),
        "--quiet",
    ]


def run_flywheel_child(
    command: list[str],
    log_path: Path,
    deadline: dt.datetime,
    why_stop: Callable[[], str],
    poll_s: float = 1.0,
    kill_after_s: float = KILL_AFTER_S,
) -> FlywheelRun:
    """Run the child with its output appended to ``log_path``; end it at the
    deadline or as soon as ``why_stop()`` names a reason."""
    started = time.monotonic()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("ab") as log:
        child = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        while child.poll() is None:
            stopped = "deadline" if dt.datetime.now(deadline.tzinfo) >= deadline else why_stop()
            if stopped:
                return _end(child, stopped, started, kill_after_s)
            time.sleep(poll_s)
    return FlywheelRun(child.returncode, seconds=time.monotonic() - started)


def _end(child: subprocess.Popen, stopped: str, started: float, kill_after_s: float) -> FlywheelRun:
    child.send_signal(signal.SIGTERM)
    try:
        child.wait(timeout=kill_after_s)
        killed = False
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()
        killed = True
    return FlywheelRun(child.returncode, stopped=stopped, killed=killed, seconds=time.monotonic() - started)
