"""The service's flywheel job: its deadline before the next night, and the
child process it ends at that deadline, when a night starts, or by force."""

from __future__ import annotations

import datetime as dt
import sys
import textwrap
import zoneinfo
from pathlib import Path

from apscheduler.triggers.cron import CronTrigger

from scheduler.flywheel_job import flywheel_deadline, run_flywheel_child

ZONE = zoneinfo.ZoneInfo("Europe/Amsterdam")

# A child that says when it got SIGTERM, then exits 3 as `selfcam flywheel` does.
POLITE = textwrap.dedent(
    """
    import signal, sys, time
    def stop(signum, frame):
        print("stopping", flush=True)
        sys.exit(3)
    signal.signal(signal.SIGTERM, stop)
    print("started", flush=True)
    time.sleep(60)
    """
)
STUBBORN = (
    "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('started', flush=True); time.sleep(60)"
)


def python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_the_deadline_is_the_margin_before_the_next_night():
    next_night = CronTrigger(hour=22, minute=0, timezone=ZONE).get_next_fire_time(
        None, dt.datetime(2026, 12, 17, 23, 30, tzinfo=ZONE)
    )
    assert flywheel_deadline(next_night, 15) == dt.datetime(2026, 12, 18, 21, 45, tzinfo=ZONE)


def test_a_child_that_finishes_is_left_alone(tmp_path: Path):
    far = dt.datetime.now(ZONE) + dt.timedelta(hours=1)
    run = run_flywheel_child(python("print('done')"), tmp_path / "flywheel.log", far, lambda: "", poll_s=0.05)
    assert (run.returncode, run.stopped, run.killed) == (0, "", False)
    assert "done" in (tmp_path / "flywheel.log").read_text()
    assert run.describe().startswith("finished")


def test_a_night_stops_the_child_with_sigterm(tmp_path: Path):
    log = tmp_path / "flywheel.log"
    far = dt.datetime.now(ZONE) + dt.timedelta(hours=1)

    def night_wants_the_rig() -> str:
        return "night" if "started" in (log.read_text() if log.exists() else "") else ""

    run = run_flywheel_child(python(POLITE), log, far, night_wants_the_rig, poll_s=0.05)
    assert (run.returncode, run.stopped, run.killed) == (3, "night", False)
    assert "stopping" in log.read_text()
    assert "the model in use is unchanged" in run.describe()


def test_the_deadline_stops_the_child(tmp_path: Path):
    soon = dt.datetime.now(ZONE) + dt.timedelta(seconds=1)
    run = run_flywheel_child(python(POLITE), tmp_path / "flywheel.log", soon, lambda: "", poll_s=0.05)
    assert (run.returncode, run.stopped) == (3, "deadline")


def test_a_child_deaf_to_sigterm_is_killed(tmp_path: Path):
    log = tmp_path / "flywheel.log"
    far = dt.datetime.now(ZONE) + dt.timedelta(hours=1)

    def service_stops() -> str:
        return "service" if "started" in (log.read_text() if log.exists() else "") else ""

    run = run_flywheel_child(python(STUBBORN), log, far, service_stops, poll_s=0.05, kill_after_s=0.5)
    assert run.killed and run.stopped == "service" and run.returncode == -9
