"""A word to the lab after each night: a short summary by e-mail and/or a
webhook (a JSON POST), from the site config's ``[notify]`` table.

The summary is sent once the night's files are all written, so sending never
delays an image; a channel that fails is tried again with a doubling back-off,
and a message that still could not be delivered waits in the state folder's
outbox and goes out with the next message (or the next start). Nothing here
raises into the night: every failure is logged and kept in the outbox.

Credentials never sit in the config: the SMTP password comes from an
environment variable (``smtp_password_env``) or from a file that only its
owner can read (``smtp_password_file``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import smtplib
import ssl
import stat
import time
import urllib.request
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from email.message import EmailMessage
from pathlib import Path
from typing import Any

from rig.files import atomic_write_text
from scheduler.runner import NightOutcome
from scheduler.site import Site
from validation.problems import bad_input
from validation.toml import resolve

log = logging.getLogger("selfcam.notify")

OUTBOX = "outbox"


@dataclass(frozen=True)
class NotifySettings:
    """The ``[notify]`` table, checked (see scheduler/site.py for its schema)."""

    email_to: tuple[str, ...] = ()
    email_from: str = ""
    smtp_host: str = ""
    smtp_port: int = 587
    smtp_user: str = ""
    smtp_password_env: str = ""
    smtp_password_file: Path | None = None
    smtp_ca_file: Path | None = None  # a lab's own mail server with its own certificate authority
    webhook_url: str = ""
    retries: int = 3
    backoff_s: float = 5.0
    timeout_s: float = 10.0

    @property
    def enabled(self) -> bool:
        return bool(self.email_to or self.webhook_url)

    def channels(self) -> list[str]:
        return (["email"] if self.email_to else []) + (["webhook"] if self.webhook_url else [])


@dataclass(frozen=True)
class NightSummary:
    """What the lab is told about one night (or a night that did not run)."""

    site: str
    night: str  # YYYY-MM-DD
    status: str  # "finished", "stopped", "crashed", "missed", "not run"
    detail: str = ""
    imaged: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # plant id -> why
    fallbacks: dict[str, str] = field(default_factory=dict)  # plant id -> which fallback
    disk_free_gb: float | None = None
    report: str = ""  # the command or path that shows the night on one page

    @property
    def subject(self) -> str:
        counts = f"{len(self.imaged)} imaged, {len(self.failed)} failed"
        return f"selfcam {self.site} {self.night}: {self.status} ({counts})"

    def text(self) -> str:
        lines = [self.subject, ""]
        if self.detail:
            lines += [self.detail, ""]
        lines.append(f"Imaged ({len(self.imaged)}): {', '.join(self.imaged) or 'none'}")
        lines += [f"Failed: {plant}: {why}" for plant, why in self.failed.items()]
        lines += [f"Fallback: {plant}: {how}" for plant, how in self.fallbacks.items()]
        if self.disk_free_gb is not None:
            lines.append(f"Disk left: {self.disk_free_gb:.1f} GB")
        if self.report:
            lines.append(f"Report: {self.report}")
        return "\n".join(lines) + "\n"

    def as_json(self) -> dict[str, Any]:
        return {"subject": self.subject, **asdict(self)}


def disk_free_gb(folder: Path) -> float | None:
    """Free space where the captures go; None when the folder is not there yet."""
    try:
        return shutil.disk_usage(folder).free / 1e9
    except OSError:
        return None


def smtp_password(settings: NotifySettings) -> str:
    """The SMTP password from its environment variable or owner-only file;
    a missing variable or a file others can read is bad input (exit 2)."""
    if settings.smtp_password_env:
        value = os.environ.get(settings.smtp_password_env)
        if value is None:
            raise bad_input(
                "notify",
                f"the environment variable {settings.smtp_password_env} is not set",
                key="smtp_password_env",
                value=settings.smtp_password_env,
            )
        return value
    if settings.smtp_password_file is not None:
        path = settings.smtp_password_file
        try:
            mode = path.stat().st_mode
        except OSError as error:
            raise bad_input(path, f"cannot read the SMTP password file: {error}", key="smtp_password_file") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise bad_input(
                path,
                f"the SMTP password file can be read by others (mode {stat.S_IMODE(mode):o}); "
                f"allowed: readable by its owner only (chmod 600)",
                key="smtp_password_file",
            )
        return path.read_text(encoding="utf-8").strip()
    return ""


def send_email(summary: NightSummary, settings: NotifySettings, password: str) -> None:
    """One message over SMTP, upgraded with STARTTLS before any login."""
    message = EmailMessage()
    message["Subject"] = summary.subject
    message["From"] = settings.email_from
    message["To"] = ", ".join(settings.email_to)
    message.set_content(summary.text())
    context = ssl.create_default_context(cafile=str(settings.smtp_ca_file) if settings.smtp_ca_file else None)
    with smtplib.SMTP(settings.smtp_host, settings.smtp_port, timeout=settings.timeout_s) as smtp:
        smtp.starttls(context=context)
        if settings.smtp_user:
            smtp.login(settings.smtp_user, password)
        smtp.send_message(message)


def send_webhook(summary: NightSummary, settings: NotifySettings) -> None:
    """POST the summary as JSON; any answer but 2xx is a failure."""
    body = json.dumps(summary.as_json()).encode("utf-8")
    request = urllib.request.Request(
        settings.webhook_url,
        data=body,
        method="POST",
        headers={"Content-Type": "application/json", "User-Agent": "selfcam"},
    )
    with urllib.request.urlopen(request, timeout=settings.timeout_s) as response:
        if not 200 <= response.status < 300:
            raise OSError(f"the webhook answered HTTP {response.status}")


class Notifier:
    """Sends summaries over the configured channels, keeping what fails in
    ``state/outbox`` for the next try."""

    def __init__(self, settings: NotifySettings, state: Path, sleep: Callable[[float], None] = time.sleep):
        self.settings = settings
        self.outbox = state / OUTBOX
        self.sleep = sleep

    def notify(self, summary: NightSummary) -> bool:
        """Queue the summary, then try to deliver everything queued. True when
        the outbox is empty afterwards. Never raises."""
        if not self.settings.enabled:
            return True
        self._queue(summary)
        return self.flush()

    def flush(self) -> bool:
        """Deliver what waits in the outbox, oldest first; stop at the first
        message that still fails after its retries (its channels are down)."""
        if not self.settings.enabled or not self.outbox.is_dir():
            return True
        for path in sorted(self.outbox.glob("*.json")):
            entry = json.loads(path.read_text(encoding="utf-8"))
            entry["pending"] = [c for c in entry["pending"] if not self._deliver(c, NightSummary(**entry["summary"]))]
            if entry["pending"]:
                atomic_write_text(path, json.dumps(entry, indent=2) + "\n")
                log.warning(
                    "notify: %s not delivered over %s; kept in %s",
                    entry["summary"]["night"],
                    ", ".join(entry["pending"]),
                    path,
                )
                return False
            path.unlink()
        return True

    def _queue(self, summary: NightSummary) -> None:
        # nanoseconds keep two messages of one second in the order they were queued
        name = f"{time.time_ns():020d}-{uuid.uuid4().hex[:8]}.json"
        entry = {"summary": asdict(summary), "pending": self.settings.channels()}
        atomic_write_text(self.outbox / name, json.dumps(entry, indent=2) + "\n")

    def _deliver(self, channel: str, summary: NightSummary) -> bool:
        """One channel, with ``retries`` more tries after doubling waits."""
        wait = self.settings.backoff_s
        for attempt in range(self.settings.retries + 1):
            try:
                if channel == "email":
                    send_email(summary, self.settings, smtp_password(self.settings))
                else:
                    send_webhook(summary, self.settings)
                log.info("notify: %s sent by %s", summary.subject, channel)
                return True
            except Exception as error:  # a message must never break the night: log every kind of failure
                log.warning(
                    "notify: %s failed (try %d of %d): %s: %s",
                    channel,
                    attempt + 1,
                    self.settings.retries + 1,
                    type(error).__name__,
                    error,
                )
            if attempt < self.settings.retries:
                self.sleep(wait)
                wait *= 2
        return False


def settings_from_site(site: Site) -> NotifySettings:
    n = site.notify
    return NotifySettings(
        email_to=n.email_to,
        email_from=n.email_from,
        smtp_host=n.smtp_host,
        smtp_port=n.smtp_port,
        smtp_user=n.smtp_user,
        smtp_password_env=n.smtp_password_env,
        smtp_password_file=resolve(site.path, n.smtp_password_file) if n.smtp_password_file else None,
        smtp_ca_file=resolve(site.path, n.smtp_ca_file) if n.smtp_ca_file else None,
        webhook_url=n.webhook_url,
        retries=n.retries,
        backoff_s=n.backoff_s,
        timeout_s=n.timeout_s,
    )


def summary_of_outcome(site: Site, outcome: NightOutcome) -> NightSummary:
    """The summary of a night that ran (or was found already done)."""
    night = outcome.night.isoformat()
    base = dict(
        site=site.name,
        night=night,
        disk_free_gb=disk_free_gb(site.output),
        report=f"selfcam report --night {night} --site {site.path}",
    )
    if outcome.run is None:
        return NightSummary(**base, status="not run", detail=outcome.skipped, imaged=outcome.already_done)
    progress = outcome.progress
    detail = [f"run {outcome.run.id}"]
    if outcome.resumed:
        detail.append(f"taken up after it was cut short ({outcome.recovery.describe() or 'nothing to repair'})")
    if progress.stopped:
        detail.append(f"stopped ({progress.stopped}): {progress.message}")
    return NightSummary(
        **base,
        status="stopped" if progress.stopped else "finished",
        detail="; ".join(detail),
        imaged=outcome.already_done + [r.plant.id for r in outcome.results if r.image],
        failed={r.plant.id: r.error for r in outcome.results if r.status == "failed"},
        fallbacks={r.plant.id: r.fallback for r in outcome.results if r.fallback},
    )


def summary_of_problem(site: Site, night: str, status: str, detail: str) -> NightSummary:
    """The summary of a night that crashed, was missed, or could not start."""
    return NightSummary(
        site=site.name,
        night=night,
        status=status,
        detail=detail,
        disk_free_gb=disk_free_gb(site.output),
        report=f"selfcam schedule --site {site.path} --status",
    )
