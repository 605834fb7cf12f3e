"""The nightly service: ``selfcam schedule --site F``.

An APScheduler 3 ``BlockingScheduler`` runs one job, ``selfcam-night``, on a
``CronTrigger`` built from the site's ``[schedule]`` in the site's timezone.
The job lives in a SQLAlchemy job store on SQLite in the site's state folder
(``jobs.sqlite``), under a fixed id with ``replace_existing``, so a restart
never adds a second one; ``coalesce`` and ``max_instances=1`` make a backlog
of missed nights one run, and ``misfire_grace_time`` (``misfire_grace_hours``)
bounds how late it may start. After downtime there is thus at most one
catch-up night, and only within that window.

A restart keeps a run that fell due while the service was down (it keeps the
stored next run time when the schedule is unchanged). A night the service was
running when it died (power cut, SIGKILL) is taken up again on start, if still
within the window; the journal makes the rerun image only the plants that
remain. SIGTERM (systemd's stop) lets the current plant finish, closes the
night's run as stopped, and exits 0. One scheduler per state folder
(``scheduler.lock``); the job drives the rig under ``rig.lock``, as
``selfcam night`` does, waiting up to ``lock_wait_minutes`` for a manual run.
The log rotates: ``selfcam.log`` plus 5 older files of 1 MB.

With ``[flywheel] enabled``, a night that finished queues a one-off job,
``selfcam-flywheel``, in the same SQLite store, on an executor of its own (so
it never holds up the night's worker): it fine-tunes the learned policy on the
rig's own pairs in a child process that must stop before the next night
(scheduler/flywheel_job.py), and is stopped at once when a night starts.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import logging.handlers
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from apscheduler.executors.pool import ThreadPoolExecutor
from apscheduler.job import Job
from apscheduler.jobstores.memory import MemoryJobStore
from apscheduler.jobstores.sqlalchemy import SQLAlchemyJobStore
from apscheduler.schedulers import SchedulerNotRunningError
from apscheduler.schedulers.base import BaseScheduler
from apscheduler.schedulers.blocking import BlockingScheduler
from apscheduler.triggers.cron import CronTrigger
from sqlalchemy.exc import OperationalError

from rig.files import atomic_write_text
from scheduler.flywheel_job import FLYWHEEL_LOG, flywheel_command, flywheel_deadline, run_flywheel_child
from scheduler.journal import JOURNAL_FOLDER, Journal, Run
from scheduler.lighting import lamp_off_at_start
from scheduler.locks import RIG_LOCK, SCHEDULER_LOCK, Busy, exclusive, holder
from scheduler.night import NightWatcher, PlantResult
from scheduler.notify import NightSummary, Notifier, settings_from_site, summary_of_outcome, summary_of_problem
from scheduler.roster import load_roster
from scheduler.runner import NightOutcome, NightRequest, run_night, sim_day, state_dir
from scheduler.site import Site, load_site
from validation.problems import BadInput

log = logging.getLogger("selfcam.service")

JOB_ID = "selfcam-night"
CATCH_UP_JOB_ID = "selfcam-catch-up"
FLYWHEEL_JOB_ID = "selfcam-flywheel"
JOB_FUNC = "scheduler.service:scheduled_night"
FLYWHEEL_FUNC = "scheduler.service:scheduled_flywheel"
JOBS_DB = "jobs.sqlite"
LOG_FILE = "selfcam.log"
LAST_JOB = "last_job.json"
LAST_FLYWHEEL = "last_flywheel.json"
LOG_BYTES, LOG_BACKUPS = 1_000_000, 5


class _Process:
    """This process's service state: the job threads read the stop request,
    the flywheel job whether a night wants the rig; a finished night queues
    the flywheel on the running scheduler."""

    stop = threading.Event()
    night_due = threading.Event()
    scheduler: BaseScheduler | None = None


def night_trigger(site: Site) -> CronTrigger:
    schedule = site.schedule
    return CronTrigger(
        hour=schedule.hour, minute=schedule.minute, day_of_week=schedule.day_of_week, timezone=site.timezone
    )


def grace_seconds(site: Site) -> int:
    return int(site.schedule.misfire_grace_hours * 3600)


def job_store(state: Path) -> SQLAlchemyJobStore:
    return SQLAlchemyJobStore(url=f"sqlite:///{(state / JOBS_DB).resolve()}")


def new_scheduler(site: Site, state: Path, kind: type[BaseScheduler] = BlockingScheduler) -> BaseScheduler:
    """The persistent store for the nightly job, a volatile one for a one-off
    catch-up, and one worker thread: one rig, one night at a time; the
    flywheel has a thread of its own, so a fine-tune never holds up a night."""
    state.mkdir(parents=True, exist_ok=True)
    return kind(
        jobstores={"default": job_store(state), "volatile": MemoryJobStore()},
        executors={"default": ThreadPoolExecutor(max_workers=1), "flywheel": ThreadPoolExecutor(max_workers=1)},
        timezone=site.timezone,
    )


def job_args(site: Site, state: Path) -> list[str]:
    return [str(site.path.resolve()), str(state.resolve())]


def register_night_job(scheduler: BaseScheduler, site: Site, state: Path) -> None:
    """Add (or replace) the nightly job. When the stored job has the same
    schedule, its next run time is kept: a night that fell due while the
    service was down is then run on start (coalesced, within the grace time)
    instead of being dropped by the replacement."""
    trigger, args = night_trigger(site), job_args(site, state)
    stored = stored_job(state)
    keep = stored is not None and _same_schedule(stored, trigger, args, grace_seconds(site))
    scheduler.add_job(
        JOB_FUNC,
        trigger,
        args=args,
        id=JOB_ID,
        name=f"selfcam night for {site.name}",
        jobstore="default",
        replace_existing=True,
        coalesce=True,
        max_instances=1,
        misfire_grace_time=grace_seconds(site),
        **({"next_run_time": stored.next_run_time} if keep else {}),
    )


def _same_schedule(job: Job, trigger: CronTrigger, args: list[str], grace: int) -> bool:
    return (
        str(job.trigger) == str(trigger)
        and str(job.trigger.timezone) == str(trigger.timezone)
        and list(job.args) == args
        and job.misfire_grace_time == grace
    )


def stored_job(state: Path) -> Job | None:
    """The nightly job as the SQLite store holds it (None before the first start)."""
    if not (state / JOBS_DB).exists():
        return None
    store = job_store(state)
    try:
        return store.lookup_job(JOB_ID)
    except OperationalError:  # the file exists but the scheduler never created its table
        return None
    finally:
        store.shutdown()


def last_fire_time(trigger: CronTrigger, now: dt.datetime, grace_s: float) -> dt.datetime | None:
    """The latest time the trigger fired in the last ``grace_s`` seconds up to ``now``."""
    fire, latest = trigger.get_next_fire_time(None, now - dt.timedelta(seconds=grace_s)), None
    while fire is not None and fire <= now:
        latest = fire
        fire = trigger.get_next_fire_time(fire, fire + dt.timedelta(seconds=1))
    return latest


def missed_night(site: Site, state: Path, now: dt.datetime) -> dt.datetime | None:
    """The night to run on start: the latest fire time within the grace window
    that no finished run served (the service was down, or died mid-night),
    unless APScheduler catches it up by itself (the stored run time is due)."""
    fire = last_fire_time(night_trigger(site), now, grace_seconds(site))
    if fire is None:
        return None
    stored = stored_job(state)
    if stored is not None and stored.next_run_time is not None and stored.next_run_time <= now:
        return None
    served = Journal(site.output, fire.date()).serving(fire.isoformat())
    return None if served is not None and served.finished else fire


def scheduled_night(site_path: str, state: str, fire_time: str | None = None) -> None:
    """The job: run (or finish) the night the schedule fired for. Re-reads the
    site and roster, so their edits apply from the next night on. The lab is
    told how it went once the night's files are written."""
    started = dt.datetime.now(dt.UTC)
    record: dict[str, Any] = {"started": started.isoformat(timespec="seconds"), "site": site_path}
    site: Site | None = None
    try:
        site = load_site(site_path)
        fire = (
            dt.datetime.fromisoformat(fire_time)
            if fire_time
            else (
                last_fire_time(night_trigger(site), dt.datetime.now(site.timezone), grace_seconds(site))
                or dt.datetime.now(site.timezone).replace(microsecond=0)
            )
        )
        night = fire.astimezone(site.timezone).date()
        record.update(fire_time=fire.isoformat(), night=night.isoformat())
        roster = load_roster(site.roster_path, site.limits)
        request = NightRequest(
            site,
            roster,
            night,
            sim_day(site, night),
            origin="schedule",
            scheduled_for=fire.isoformat(),
            lock_wait_s=site.schedule.lock_wait_minutes * 60,
        )
        _Process.night_due.set()  # a fine-tune still running stops now and frees the rig
        try:
            outcome = run_night(request, should_stop=_Process.stop.is_set, watcher=LogWatcher())
        finally:
            _Process.night_due.clear()
        record.update(_outcome_record(outcome))
        _notify(site, state, summary_of_outcome(site, outcome))
        if site.flywheel.enabled and outcome.run is not None and not outcome.progress.stopped:
            queue_flywheel(site, Path(state))
    except BadInput as error:
        record["result"] = "bad input: " + "; ".join(str(p) for p in error.problems)
        log.error("night not run: %s", record["result"])
        _notify_problem(site, state, record, "not run")
    except Busy as error:
        record["result"] = f"rig busy: {error}"
        log.error("night not run: %s", record["result"])
        _notify_problem(site, state, record, "not run")
    except Exception as error:  # recorded for --status, then APScheduler logs the traceback
        record["result"] = f"error: {type(error).__name__}: {error}"
        _write_last_job(Path(state), record)
        _notify_problem(site, state, record, "crashed")
        raise
    _write_last_job(Path(state), record)


def queue_flywheel(site: Site, state: Path) -> None:
    """Add the one-off flywheel job to the running scheduler's store, to run
    now; it may start late (after a restart) only until its deadline."""
    scheduler, now = _Process.scheduler, dt.datetime.now(site.timezone)
    next_night = night_trigger(site).get_next_fire_time(None, now)
    if scheduler is None or next_night is None:
        return
    deadline = flywheel_deadline(next_night, site.flywheel.margin_minutes)
    if deadline <= now:
        return
    scheduler.add_job(
        FLYWHEEL_FUNC,
        "date",
        run_date=now,
        args=job_args(site, state),
        id=FLYWHEEL_JOB_ID,
        name=f"selfcam flywheel for {site.name}",
        jobstore="default",
        executor="flywheel",
        replace_existing=True,
        misfire_grace_time=max(1, int((deadline - now).total_seconds())),
    )
    log.info("flywheel queued: fine-tuning until %s at the latest", deadline.isoformat(timespec="minutes"))


def scheduled_flywheel(site_path: str, state: str) -> None:
    """The flywheel job: ``selfcam flywheel`` in a child process until its
    deadline, ended early when a night starts or the service stops."""
    started = dt.datetime.now(dt.UTC)
    record: dict[str, Any] = {"started": started.isoformat(timespec="seconds"), "site": site_path}
    site = load_site(site_path)
    now = dt.datetime.now(site.timezone)
    next_night = night_trigger(site).get_next_fire_time(None, now)
    deadline = None if next_night is None else flywheel_deadline(next_night, site.flywheel.margin_minutes)
    if next_night is None or deadline is None or deadline <= now:
        record["result"] = "not run: the next night is too near"
    else:
        record["until"] = deadline.isoformat()
        run = run_flywheel_child(
            flywheel_command(site.path, next_night), Path(state) / FLYWHEEL_LOG, deadline, _why_stop_flywheel
        )
        record.update(result=run.describe(), returncode=run.returncode, stopped=run.stopped, killed=run.killed)
    log.info("flywheel: %s (its log: %s)", record["result"], Path(state) / FLYWHEEL_LOG)
    _write_last_job(Path(state), record, LAST_FLYWHEEL)


def _why_stop_flywheel() -> str:
    if _Process.stop.is_set():
        return "service"
    return "night" if _Process.night_due.is_set() else ""


def _notify(site: Site, state: str | Path, summary: NightSummary) -> None:
    Notifier(settings_from_site(site), Path(state)).notify(summary)


def _notify_problem(site: Site | None, state: str, record: dict[str, Any], status: str) -> None:
    """Tell the lab about a night that did not run or crashed (a site that
    cannot be read names no one to tell: its problem is in the log)."""
    if site is not None:
        night = record.get("night", dt.date.today().isoformat())
        _notify(site, state, summary_of_problem(site, night, status, record["result"]))


def _outcome_record(outcome: NightOutcome) -> dict[str, Any]:
    if outcome.run is None:
        return {"result": f"skipped: {outcome.skipped}"}
    progress = outcome.progress
    result = f"stopped ({progress.stopped}): {progress.message}" if progress.stopped else "finished"
    return {
        "result": result,
        "run": outcome.run.id,
        "resumed": outcome.resumed,
        "imaged": [r.plant.id for r in outcome.results if r.image] + outcome.already_done,
        "failed": {r.plant.id: r.error for r in outcome.results if r.status == "failed"},
        "fallbacks": {r.plant.id: r.fallback for r in outcome.results if r.fallback},
    }


def _write_last_job(state: Path, record: dict[str, Any], name: str = LAST_JOB) -> None:
    """How the last job (the night's, or the flywheel's) ended, for --status."""
    record["ended"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    atomic_write_text(state / name, json.dumps(record, indent=2) + "\n")


class LogWatcher(NightWatcher):
    def plant_done(self, result: PlantResult) -> None:
        level = logging.WARNING if result.status == "failed" or result.fallback else logging.INFO
        log.log(
            level,
            "%s: %s after %d moves%s%s",
            result.plant.id,
            result.status,
            result.steps,
            f", fallback {result.fallback}" if result.fallback else "",
            f" ({result.error})" if result.error else "",
        )


def setup_logging(state: Path) -> Path:
    """Log to a rotating file in the state folder and to stderr (systemd's journal)."""
    path = state / LOG_FILE
    file_handler = logging.handlers.RotatingFileHandler(
        path, maxBytes=LOG_BYTES, backupCount=LOG_BACKUPS, encoding="utf-8"
    )
    stream_handler = logging.StreamHandler(sys.stderr)
    formatter = logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    root = logging.getLogger()
    for handler in (file_handler, stream_handler):
        handler.setFormatter(formatter)
        root.addHandler(handler)
    root.setLevel(logging.INFO)
    return path


def serve(site: Site) -> int:
    """Run the service until SIGTERM or SIGINT. Raises Busy when another
    scheduler serves this state folder."""
    state = state_dir(site)
    state.mkdir(parents=True, exist_ok=True)
    with exclusive(state / SCHEDULER_LOCK, f"selfcam schedule --site {site.path}"):
        log_path = setup_logging(state)
        lamp_off_at_start(site, state)
        scheduler = _Process.scheduler = new_scheduler(site, state)
        register_night_job(scheduler, site, state)
        _add_catch_up(scheduler, site, state)
        # messages a down mail server or webhook kept from earlier nights; a thread, so the schedule is not held up
        threading.Thread(target=Notifier(settings_from_site(site), state).flush, name="outbox", daemon=True).start()
        _stop_on_signals(scheduler)
        log.info(
            "serving %s (%s): %s in %s, grace %g h; state in %s, log %s",
            site.name,
            site.path,
            night_trigger(site),
            site.timezone,
            grace_seconds(site) / 3600,
            state,
            log_path,
        )
        scheduler.start()  # returns once a signal has shut it down and the running night has stopped
        log.info("scheduler stopped")
    return 0


def _add_catch_up(scheduler: BaseScheduler, site: Site, state: Path) -> None:
    fire = missed_night(site, state, dt.datetime.now(site.timezone))
    if fire is None:
        return
    log.warning("the night scheduled for %s was not completed; running it now", fire.isoformat())
    _notify(
        site,
        state,
        summary_of_problem(
            site,
            fire.date().isoformat(),
            "missed",
            f"the night scheduled for {fire.isoformat()} was not completed "
            "(the service was down or stopped mid-night); running it now",
        ),
    )
    scheduler.add_job(
        JOB_FUNC,
        "date",
        run_date=dt.datetime.now(site.timezone),
        args=[*job_args(site, state), fire.isoformat()],
        id=CATCH_UP_JOB_ID,
        name=f"catch-up of {fire.date()}",
        jobstore="volatile",
        replace_existing=True,
        misfire_grace_time=grace_seconds(site),
    )


def _stop_on_signals(scheduler: BaseScheduler) -> None:
    """The night stops after its current plant; the scheduler is shut down from
    a thread, since a signal handler must not wait on the scheduler's locks."""

    def handler(signum: int, frame) -> None:
        if _Process.stop.is_set():
            return
        log.info("received %s: stopping after the current plant", signal.Signals(signum).name)
        _Process.stop.set()
        threading.Thread(target=_shut_down, args=(scheduler,), name="shutdown").start()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _shut_down(scheduler: BaseScheduler) -> None:
    try:
        scheduler.shutdown(wait=True)  # waits for the running night to stop
    except SchedulerNotRunningError:  # already shutting down
        pass


# -- status ------------------------------------------------------------------------------------


@dataclass
class ServiceStatus:
    site: Site
    state: Path
    job: Job | None
    scheduler_holder: str | None
    rig_holder: str | None
    last_job: dict[str, Any] | None
    last_night: tuple[dt.date, Run] | None
    last_flywheel: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        night = self.last_night
        return {
            "site": str(self.site.path),
            "state": str(self.state),
            "job_id": JOB_ID,
            "schedule": str(night_trigger(self.site)),
            "timezone": str(self.site.timezone),
            "registered": self.job is not None,
            "next_run": self.job.next_run_time.isoformat() if self.job and self.job.next_run_time else None,
            "scheduler": self.scheduler_holder,
            "rig": self.rig_holder,
            "last_job": self.last_job,
            "last_night": None
            if night is None
            else {
                "night": night[0].isoformat(),
                "run": night[1].id,
                "origin": night[1].origin,
                "state": night[1].state,
                "imaged": sorted(night[1].done),
                "failed": night[1].failed,
                "fallbacks": night[1].fallbacks,
                "stop_reason": night[1].stop_reason,
                "stop_message": night[1].stop_message,
            },
            "last_flywheel": self.last_flywheel,
            "log": str(self.state / LOG_FILE),
        }


def service_status(site: Site) -> ServiceStatus:
    state = state_dir(site)
    return ServiceStatus(
        site,
        state,
        stored_job(state),
        holder(state / SCHEDULER_LOCK),
        holder(state / RIG_LOCK),
        _read_record(state / LAST_JOB),
        latest_night(site.output),
        _read_record(state / LAST_FLYWHEEL),
    )


def _read_record(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def latest_night(captures: Path) -> tuple[dt.date, Run] | None:
    """The most recent night with a journal, and its last run."""
    for path in sorted((captures / JOURNAL_FOLDER).glob("*.jsonl"), reverse=True):
        try:
            night = dt.date.fromisoformat(path.stem)
        except ValueError:
            continue
        runs = Journal(captures, night).runs()
        if runs:
            return night, runs[-1]
    return None


def format_status(status: ServiceStatus) -> str:
    d = status.as_dict()
    lines = [
        f"site      {d['site']} ({status.site.name})",
        f"schedule  {d['schedule']} in {d['timezone']}, grace {grace_seconds(status.site) / 3600:g} h, "
        f"job {JOB_ID}" + ("" if d["registered"] else " (not registered yet: start `selfcam schedule`)"),
        f"next run  {d['next_run'] or '-'}",
        f"service   {'running: ' + d['scheduler'] if d['scheduler'] else 'not running'}",
        f"rig       {'in use: ' + d['rig'] if d['rig'] else 'free'}",
    ]
    if d["last_job"]:
        job = d["last_job"]
        lines.append(f"last job  {job.get('started')} night {job.get('night', '?')}: {job.get('result')}")
    if d["last_night"]:
        n = d["last_night"]
        stop = f" ({n['stop_reason']}: {n['stop_message']})" if n["stop_reason"] else ""
        lines.append(
            f"last night {n['night']} run {n['run']} ({n['origin']}): {n['state']}{stop}; "
            f"{len(n['imaged'])} imaged, {len(n['failed'])} failed, {len(n['fallbacks'])} fallbacks"
        )
        lines += [f"          failed {plant}: {why}" for plant, why in n["failed"].items()]
    if d["last_flywheel"]:
        fly = d["last_flywheel"]
        lines.append(f"flywheel  {fly.get('started')}: {fly.get('result')} (log {status.state / FLYWHEEL_LOG})")
    lines.append(f"log       {d['log']}")
    return "\n".join(lines)
