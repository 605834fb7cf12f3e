"""The nightly service: APScheduler's real SQLite job store (no mocks), the
trigger from the site config, restart without a duplicate job, the catch-up
rules after downtime, the locks, and a real `selfcam schedule` process that
runs a night, is stopped by SIGTERM mid-night and takes the night up again."""

from __future__ import annotations

import datetime as dt
import json
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import zoneinfo
from pathlib import Path

from apscheduler.events import EVENT_JOB_ERROR, EVENT_JOB_EXECUTED, EVENT_JOB_MISSED
from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.cron import CronTrigger

from scheduler.captures import CaptureStore
from scheduler.cli import main
from scheduler.flywheel_job import FLYWHEEL_LOG
from scheduler.journal import Journal, audit_night
from scheduler.locks import RIG_LOCK, exclusive, holder
from scheduler.runner import state_dir
from scheduler.service import (
    FLYWHEEL_JOB_ID,
    JOB_ID,
    JOBS_DB,
    LAST_FLYWHEEL,
    _Process,
    job_store,
    last_fire_time,
    missed_night,
    new_scheduler,
    night_trigger,
    register_night_job,
    scheduled_night,
    stored_job,
)
from scheduler.site import load_site
from tests.conftest import REPO
from tests.night_sites import SIX_PLANTS, small_frames

LONDON = zoneinfo.ZoneInfo("Europe/London")  # the test site's timezone


def scheduled_site(sim_site: Path, fire: dt.datetime | None = None, grace_hours: float = 6.0, **schedule) -> Path:
    """The test site at 320×180 with a [schedule] firing daily at ``fire``'s time of day."""
    text = small_frames(sim_site.read_text())
    if fire is not None:
        schedule = {"hour": fire.hour, "minute": fire.minute, **schedule}
    lines = "".join(f"{key} = {json.dumps(value)}\n" for key, value in schedule.items())
    sim_site.write_text(text + f"\n[schedule]\n{lines}misfire_grace_hours = {grace_hours}\n")
    return sim_site


def minutes_ago(minutes: float) -> dt.datetime:
    return (dt.datetime.now(LONDON) - dt.timedelta(minutes=minutes)).replace(second=0, microsecond=0)


def job_rows(state: Path) -> int:
    with sqlite3.connect(state / JOBS_DB) as db:
        return db.execute("select count(*) from apscheduler_jobs").fetchone()[0]


def register_and_stop(site_path: Path) -> None:
    """What a service start does to the store, without waiting for a night."""
    site = load_site(site_path)
    scheduler = new_scheduler(site, state_dir(site), BackgroundScheduler)
    register_night_job(scheduler, site, state_dir(site))
    scheduler.start(paused=True)
    scheduler.shutdown()


def down_since(site_path: Path, next_run_time: dt.datetime) -> None:
    """Leave the store as a service that stopped long ago left it: its job's
    next run time in the past. (Through the store itself: a scheduler shut down
    with a job due would still submit it once on its way out.)"""
    register_and_stop(site_path)
    site = load_site(site_path)
    store = job_store(state_dir(site))
    store.start(new_scheduler(site, state_dir(site), BackgroundScheduler), "default")  # never started itself
    job = store.lookup_job(JOB_ID)
    job._modify(next_run_time=next_run_time)  # as the scheduler does when it reschedules a job
    store.update_job(job)
    store.shutdown()


# -- the trigger and the store -------------------------------------------------------------------


def test_the_trigger_is_the_site_schedule_in_the_site_timezone(sim_site):
    site = load_site(scheduled_site(sim_site, hour=21, minute=30, day_of_week="mon-fri"))
    trigger = night_trigger(site)
    zone = site.timezone
    summer = trigger.get_next_fire_time(None, dt.datetime(2026, 7, 4, 12, tzinfo=zone))  # a Saturday
    assert summer == dt.datetime(2026, 7, 6, 21, 30, tzinfo=zone) and summer.utcoffset() == dt.timedelta(hours=1)
    winter = trigger.get_next_fire_time(None, dt.datetime(2026, 12, 8, 22, tzinfo=zone))
    assert winter == dt.datetime(2026, 12, 9, 21, 30, tzinfo=zone) and winter.utcoffset() == dt.timedelta(0)


def test_a_bad_cron_field_is_bad_input_naming_file_line_and_key(sim_site, capsys):
    site = scheduled_site(sim_site, hour="25")
    assert main(["schedule", "--site", str(site), "--status"]) == 2
    error = capsys.readouterr().err
    line = site.read_text().splitlines().index('hour = "25"') + 1
    assert f"site.toml:{line}: [schedule] hour = '25'" in error


def test_restarting_keeps_one_job_with_the_reliability_settings(sim_site):
    site_path = scheduled_site(sim_site, hour=22, minute=0)
    for _ in range(3):
        register_and_stop(site_path)
    site = load_site(site_path)
    state = state_dir(site)
    assert job_rows(state) == 1
    job = stored_job(state)
    assert job.id == JOB_ID and job.coalesce is True and job.max_instances == 1
    assert job.misfire_grace_time == 6 * 3600 and str(job.trigger) == str(night_trigger(site))
    assert job.next_run_time == night_trigger(site).get_next_fire_time(None, dt.datetime.now(site.timezone))


def test_a_changed_schedule_replaces_the_job(sim_site):
    site_path = scheduled_site(sim_site, hour=22, minute=0)
    register_and_stop(site_path)
    site_path.write_text(site_path.read_text().replace("hour = 22", "hour = 3"))
    register_and_stop(site_path)
    state = state_dir(load_site(site_path))
    assert job_rows(state) == 1 and stored_job(state).next_run_time.hour == 3


def _run_due_jobs(site_path: Path, timeout: float = 90.0) -> list:
    """Start the service's scheduler (in the background) on the stored job and
    collect what APScheduler did with it until it has done something."""
    site = load_site(site_path)
    scheduler = new_scheduler(site, state_dir(site), BackgroundScheduler)
    register_night_job(scheduler, site, state_dir(site))
    events, done = [], threading.Event()

    def listen(event) -> None:
        events.append(event)
        done.set()

    scheduler.add_listener(listen, EVENT_JOB_EXECUTED | EVENT_JOB_MISSED | EVENT_JOB_ERROR)
    scheduler.start()
    assert done.wait(timeout)
    time.sleep(1.0)  # a second run, if APScheduler wrongly made one, would be submitted by now
    scheduler.shutdown(wait=True)
    return events


def test_after_days_down_one_catch_up_night_runs_for_the_latest_fire_time(sim_site):
    fire = minutes_ago(60)
    site_path = scheduled_site(sim_site, fire)
    down_since(site_path, fire - dt.timedelta(days=3))  # down for three nights
    events = _run_due_jobs(site_path)
    assert [e.code for e in events] == [EVENT_JOB_EXECUTED] and events[0].scheduled_run_time == fire
    site = load_site(site_path)
    journals = sorted(p.stem for p in (site.output / "journal").glob("*.jsonl"))
    assert journals == [fire.date().isoformat()]  # the latest night only, not the three missed ones
    run = Journal(site.output, fire.date()).runs()
    assert len(run) == 1 and run[0].finished and run[0].origin == "schedule"
    assert run[0].serves == [fire.isoformat()] and sorted(run[0].done) == ["A1", "A2", "B3"]
    assert stored_job(state_dir(site)).next_run_time == fire + dt.timedelta(days=1)
    assert json.loads((state_dir(site) / "last_job.json").read_text())["result"] == "finished"


def test_a_night_missed_by_more_than_the_grace_time_is_not_run(sim_site):
    fire = minutes_ago(7 * 60)
    site_path = scheduled_site(sim_site, fire, grace_hours=6.0)
    down_since(site_path, fire)
    events = _run_due_jobs(site_path)
    assert [e.code for e in events] == [EVENT_JOB_MISSED]
    site = load_site(site_path)
    assert not (site.output / "journal").exists()
    assert stored_job(state_dir(site)).next_run_time == fire + dt.timedelta(days=1)
    assert missed_night(site, state_dir(site), dt.datetime.now(site.timezone)) is None


def test_last_fire_time_is_the_latest_within_the_grace_window():
    trigger, zone = CronTrigger(hour=22, minute=0, timezone=LONDON), LONDON
    evening = dt.datetime(2026, 12, 8, 23, 30, tzinfo=zone)
    assert last_fire_time(trigger, evening, 6 * 3600) == dt.datetime(2026, 12, 8, 22, 0, tzinfo=zone)
    assert last_fire_time(trigger, dt.datetime(2026, 12, 9, 3, 59, tzinfo=zone), 6 * 3600) == dt.datetime(
        2026, 12, 8, 22, 0, tzinfo=zone
    )
    assert last_fire_time(trigger, dt.datetime(2026, 12, 9, 4, 1, tzinfo=zone), 6 * 3600) is None
    assert last_fire_time(trigger, dt.datetime(2026, 12, 8, 21, 59, tzinfo=zone), 6 * 3600) is None


def test_on_start_a_night_cut_short_within_the_window_is_taken_up(sim_site):
    fire = minutes_ago(30)
    site = load_site(scheduled_site(sim_site, fire))
    state, now = state_dir(site), dt.datetime.now(site.timezone)
    assert missed_night(site, state, now) == fire  # never run: a catch-up
    register_and_stop(site.path)  # the store's next run is tomorrow, as after a night was submitted
    journal = Journal(site.output, fire.date())
    run = journal.start_run("schedule", ["A1", "A2", "B3"], "classical", fire.isoformat())
    assert missed_night(site, state, now) == fire  # started, then the power went
    journal.append("finished", run.id, images=3, failed=[])
    assert missed_night(site, state, now) is None  # done: nothing to catch up


def test_a_night_a_person_ran_after_the_missed_time_is_not_caught_up_again(sim_site):
    fire = minutes_ago(30)
    site = load_site(scheduled_site(sim_site, fire))
    journal = Journal(site.output, fire.date())
    run = journal.start_run("manual", ["A1", "A2", "B3"], "classical", None)  # selfcam night, just now
    journal.append("finished", run.id, images=3, failed=[])
    assert missed_night(site, state_dir(site), dt.datetime.now(site.timezone)) is None


# -- locks ----------------------------------------------------------------------------------------


def test_a_night_refuses_to_drive_a_rig_someone_else_drives(sim_site, capsys):
    site = load_site(scheduled_site(sim_site, hour=22, minute=0))
    with exclusive(state_dir(site) / RIG_LOCK, "a test holding the rig"):
        assert main(["night", "--site", str(site.path), "--day", "7", "--quiet"]) == 1
    error = capsys.readouterr().err
    assert "the rig is busy" in error and "a test holding the rig" in error
    assert holder(state_dir(site) / RIG_LOCK) is None


# -- the real service ------------------------------------------------------------------------------


def _start_service(site: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "scheduler.cli", "schedule", "--site", str(site)],
        cwd=REPO,
        stdout=open(log, "a"),
        stderr=subprocess.STDOUT,
    )


def _wait_for(condition, timeout: float = 90.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _status(site: Path) -> dict:
    done = subprocess.run(
        [sys.executable, "-m", "scheduler.cli", "schedule", "--site", str(site), "--status", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_the_service_runs_a_missed_night_stops_on_sigterm_and_takes_it_up_on_restart(sim_site, tmp_path):
    fire = minutes_ago(20)
    site_path = scheduled_site(sim_site, fire)
    (sim_site.parent / "roster.toml").write_text(SIX_PLANTS)
    site = load_site(site_path)
    night_folder, journal = site.output / fire.date().isoformat(), Journal(site.output, fire.date())
    log = tmp_path / "service.out"

    first = _start_service(site_path, log)
    _wait_for(lambda: night_folder.exists() and any(night_folder.glob("*.png")), what="the first image")
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=60) == 0
    runs = journal.runs()
    assert len(runs) == 1 and runs[0].state == "stopped" and runs[0].stop_reason == "signal"
    assert 1 <= len(runs[0].done) < 6

    second = _start_service(site_path, log)
    try:
        _wait_for(lambda: journal.runs()[-1].finished, what="the night to be taken up and finished")
        status = _status(site_path)
        assert status["scheduler"].startswith("pid ") and status["last_night"]["state"] == "finished"
        assert status["next_run"] == (fire + dt.timedelta(days=1)).isoformat()
        assert status["last_job"]["result"] == "finished" and status["last_job"]["night"] == fire.date().isoformat()
        rival = subprocess.run(
            [sys.executable, "-m", "scheduler.cli", "schedule", "--site", str(site_path)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert rival.returncode == 1 and "another scheduler serves this site" in rival.stderr
    finally:
        second.send_signal(signal.SIGTERM)
        assert second.wait(timeout=60) == 0

    runs = journal.runs()
    assert len(runs) == 1 and runs[0].resumes == 1 and sorted(runs[0].done) == [f"P{i}" for i in range(6)]
    assert audit_night(CaptureStore(site.output), fire.date()) == []
    assert len(list(night_folder.glob("*.png"))) == 6
    assert job_rows(state_dir(site)) == 1
    text = (state_dir(site) / "selfcam.log").read_text()
    assert text.count("serving test-bench") == 2 and text.count("scheduler stopped") == 2
    assert "received SIGTERM" in text and "not completed; running it now" in text
    assert holder(state_dir(site) / "scheduler.lock") is None


def test_a_finished_night_queues_the_flywheel_in_the_store_and_it_runs_on_its_own_thread(sim_site):
    """With [flywheel] enabled, the night's job adds the one-off flywheel job to
    the same SQLite store; it runs the real `selfcam flywheel` as a child on
    the flywheel's own executor (here too few pairs: it says so and exits 0)."""
    fire = minutes_ago(5)
    site_path = scheduled_site(sim_site, fire)
    site_path.write_text(site_path.read_text() + "\n[flywheel]\nkeep_pairs = true\nenabled = true\nmin_pairs = 1000\n")
    site = load_site(site_path)
    state = state_dir(site)
    scheduler = new_scheduler(site, state, BackgroundScheduler)
    ran = threading.Event()
    scheduler.add_listener(
        lambda event: ran.set() if event.job_id == FLYWHEEL_JOB_ID else None, EVENT_JOB_EXECUTED | EVENT_JOB_ERROR
    )
    scheduler.start(paused=True)
    _Process.scheduler = scheduler
    try:
        scheduled_night(str(site_path), str(state), fire.isoformat())
        job = scheduler.get_job(FLYWHEEL_JOB_ID)
        assert job is not None and job.executor == "flywheel"
        assert job_store(state).lookup_job(FLYWHEEL_JOB_ID) is not None  # in the SQLite store, beside the night's
        scheduler.resume()
        assert ran.wait(120)
    finally:
        _Process.scheduler = None
        scheduler.shutdown(wait=True)
    record = json.loads((state / LAST_FLYWHEEL).read_text())
    assert record["result"].startswith("finished") and record["returncode"] == 0, record
    assert "fewer than [flywheel] min_pairs = 1000" in (state / FLYWHEEL_LOG).read_text()
    assert (site.output / "pairs" / fire.date().isoformat() / "labels.csv").is_file()
