"""A word to the lab: a real SMTP server with STARTTLS and login (aiosmtpd) and
a real HTTP server on loopback receive each night's summary; failures are
retried with back-off and kept in the outbox; bad settings name their key."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import socket
import ssl
import threading
import time
from email import message_from_bytes
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

pytest.importorskip("aiosmtpd", reason="the notify tests need aiosmtpd (pip install -e '.[dev]')")
from aiosmtpd.controller import Controller  # noqa: E402
from aiosmtpd.smtp import AuthResult  # noqa: E402
from cryptography import x509  # noqa: E402
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402

from rig.calibration.model import Calibration  # noqa: E402
from scheduler.cli import main  # noqa: E402
from scheduler.locks import RIG_LOCK, exclusive  # noqa: E402
from scheduler.notify import OUTBOX, NightSummary, Notifier, NotifySettings  # noqa: E402
from scheduler.runner import state_dir  # noqa: E402
from scheduler.service import scheduled_night  # noqa: E402
from scheduler.site import load_site  # noqa: E402
from tests.night_sites import small_frames  # noqa: E402
from validation.problems import BadInput  # noqa: E402

PASSWORD_ENV = "SELFCAM_TEST_SMTP_PASSWORD"


def self_signed(folder: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 and localhost, and its key (PEM files)."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = dt.datetime.now(dt.UTC)
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    cert_path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_path, key_path


def free_port() -> int:
    """A loopback port nothing listens on (aiosmtpd checks its own port on start, so 0 will not do)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Inbox:
    """aiosmtpd handler: keeps every message it accepts, with who logged in."""

    def __init__(self):
        self.messages: list = []
        self.arrived = threading.Event()

    async def handle_DATA(self, server, session, envelope):
        message = message_from_bytes(envelope.content)
        self.messages.append((message, session.authenticated, envelope.rcpt_tos))
        self.arrived.set()
        return "250 OK"


@pytest.fixture
def smtp_server(tmp_path: Path):
    """A real SMTP server on loopback that requires STARTTLS before AUTH."""
    cert, key = self_signed(tmp_path)
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.load_cert_chain(cert, key)
    inbox = Inbox()

    def authenticate(server, session, envelope, mechanism, auth_data):
        good = auth_data.login == b"lab" and auth_data.password == b"s3cret"
        return AuthResult(success=good)

    controller = Controller(
        inbox,
        hostname="127.0.0.1",
        port=free_port(),
        tls_context=context,
        require_starttls=True,
        authenticator=authenticate,
        auth_require_tls=True,
    )
    controller.start()
    try:
        yield controller.port, cert, inbox
    finally:
        controller.stop()


class Hook(BaseHTTPRequestHandler):
    failures_left = 0
    received: list = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        if type(self).failures_left > 0:
            type(self).failures_left -= 1
            self.send_response(503)
        else:
            type(self).received.append((self.headers["Content-Type"], json.loads(body)))
            self.send_response(204)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture
def webhook():
    """A real HTTP server on loopback; set ``handler.failures_left`` to refuse the first posts."""
    handler = type("Handler", (Hook,), {"received": [], "failures_left": 0})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/selfcam", handler
    finally:
        server.shutdown()
        server.server_close()


def summary(**changes) -> NightSummary:
    fields = dict(
        site="bench",
        night="2026-12-08",
        status="finished",
        imaged=["A1", "A2"],
        failed={"B3": "camera gave no frame"},
        fallbacks={"A2": "classical"},
        disk_free_gb=12.5,
        report="selfcam report --night 2026-12-08",
    )
    return NightSummary(**{**fields, **changes})


def lab_mail(port: int, cert: Path, **password) -> NotifySettings:
    """E-mail to the lab through the test's SMTP server, logging in as "lab"."""
    return NotifySettings(
        email_to=("lab@example.org",),
        email_from="selfcam@example.org",
        smtp_host="127.0.0.1",
        smtp_port=port,
        smtp_user="lab",
        smtp_ca_file=cert,
        retries=0,
        **password,
    )


def with_notify(site_path: Path, table: str) -> Path:
    site_path.write_text(small_frames(site_path.read_text()) + "\n[notify]\n" + table)
    return site_path


def test_email_goes_over_starttls_with_login(smtp_server, tmp_path, monkeypatch):
    port, cert, inbox = smtp_server
    monkeypatch.setenv(PASSWORD_ENV, "s3cret")
    settings = lab_mail(port, cert, smtp_password_env=PASSWORD_ENV)
    assert Notifier(settings, tmp_path).notify(summary())
    message, authenticated, recipients = inbox.messages[0]
    assert authenticated and recipients == ["lab@example.org"]
    assert message["Subject"] == "selfcam bench 2026-12-08: finished (2 imaged, 1 failed)"
    body = message.get_payload()
    assert "Failed: B3: camera gave no frame" in body and "Disk left: 12.5 GB" in body
    assert not list((tmp_path / OUTBOX).glob("*.json")), "a delivered message stays in the outbox"


def test_a_password_file_others_can_read_is_refused(smtp_server, tmp_path):
    port, cert, inbox = smtp_server
    secret = tmp_path / "smtp-password"
    secret.write_text("s3cret\n")
    secret.chmod(0o644)
    settings = lab_mail(port, cert, smtp_password_file=secret)
    notifier = Notifier(settings, tmp_path)
    assert not notifier.notify(summary())
    assert not inbox.messages
    secret.chmod(0o600)
    assert notifier.flush() and len(inbox.messages) == 1, "the kept message goes out once the file is private"


def test_webhook_is_retried_with_back_off(webhook, tmp_path):
    url, handler = webhook
    handler.failures_left = 2
    waits: list[float] = []
    settings = NotifySettings(webhook_url=url, retries=3, backoff_s=1.5)
    assert Notifier(settings, tmp_path, sleep=waits.append).notify(summary())
    assert waits == [1.5, 3.0], "two refusals, two doubling waits"
    content_type, body = handler.received[0]
    assert content_type == "application/json"
    assert body["status"] == "finished" and body["failed"] == {"B3": "camera gave no frame"}
    assert body["subject"].startswith("selfcam bench 2026-12-08")


def test_undelivered_messages_wait_in_the_outbox_and_go_next_time(webhook, tmp_path):
    url, handler = webhook
    down = NotifySettings(webhook_url="http://127.0.0.1:9/none", retries=1, backoff_s=0.0, timeout_s=2)
    assert not Notifier(down, tmp_path, sleep=lambda s: None).notify(summary(night="2026-12-07"))
    assert len(list((tmp_path / OUTBOX).glob("*.json"))) == 1
    up = NotifySettings(webhook_url=url, retries=0)
    assert Notifier(up, tmp_path).notify(summary(night="2026-12-08"))
    assert [body["night"] for _, body in handler.received] == ["2026-12-07", "2026-12-08"], "oldest first"
    assert not list((tmp_path / OUTBOX).glob("*.json"))


def test_a_failed_night_is_told_by_email_within_a_minute(smtp_server, sim_site, monkeypatch):
    """A night stopped by a full disk: the lab's mail server has its message
    well within 60 s of the start, and the exit code is still the night's."""
    port, cert, inbox = smtp_server
    monkeypatch.setenv(PASSWORD_ENV, "s3cret")
    sim_site.write_text(
        sim_site.read_text().replace('output = "captures"', 'output = "captures"\nmin_free_mb = 10000000')
    )
    with_notify(
        sim_site,
        f'email_to = ["lab@example.org"]\nemail_from = "selfcam@example.org"\n'
        f'smtp_host = "127.0.0.1"\nsmtp_port = {port}\nsmtp_user = "lab"\n'
        f'smtp_password_env = "{PASSWORD_ENV}"\nsmtp_ca_file = "{cert}"\nretries = 1\n',
    )
    started = time.monotonic()
    assert main(["night", "--site", str(sim_site), "--date", "2026-12-08", "--quiet"]) == 1
    assert inbox.arrived.wait(60 - (time.monotonic() - started))
    message = inbox.messages[0][0]
    assert message["Subject"] == "selfcam test-bench 2026-12-08: stopped (0 imaged, 0 failed)"
    assert "stopped (disk)" in message.get_payload()


def test_a_scheduled_night_that_cannot_start_is_told(webhook, sim_site):
    """The service's night with a gimbal port that is gone: not run, and why."""
    url, handler = webhook
    sim_site.write_text(
        sim_site.read_text()
        .replace('[gimbal]\nbackend = "sim"', '[gimbal]\nbackend = "grbl"\nport = "/nonexistent/tty"')
        .replace('[camera]\nbackend = "sim"', '[camera]\nbackend = "opencv"\nsource = "/none.mp4"')
        .replace('output = "captures"', 'output = "captures"\ncalibration = "cal.json"')
    )
    Calibration.ideal(320, 180, 800.0, rig_id="absent-rig").save(sim_site.parent / "cal.json")
    with_notify(sim_site, f'webhook_url = "{url}"\nretries = 0\n')
    site = load_site(sim_site)
    scheduled_night(str(sim_site), str(state_dir(site)), "2026-12-08T22:00:00+00:00")
    _, body = handler.received[0]
    assert body["status"] == "not run" and body["night"] == "2026-12-08"
    assert "no such serial port" in body["detail"]


def test_a_night_that_finds_the_rig_busy_is_told_by_webhook(webhook, sim_site):
    url, handler = webhook
    with_notify(sim_site, f'webhook_url = "{url}"\nretries = 0\n')
    sim_site.write_text(sim_site.read_text() + "\n[schedule]\nlock_wait_minutes = 0.0\n")
    site = load_site(sim_site)
    state = state_dir(site)
    with exclusive(state / RIG_LOCK, "another night"):
        scheduled_night(str(sim_site), str(state), "2026-12-08T22:00:00+00:00")
    _, body = handler.received[0]
    assert body["status"] == "not run" and "rig busy" in body["detail"] and body["night"] == "2026-12-08"


def test_a_simulated_night_sends_its_summary(webhook, sim_site):
    url, handler = webhook
    with_notify(sim_site, f'webhook_url = "{url}"\n')
    assert main(["night", "--site", str(sim_site), "--day", "3", "--quiet"]) == 0
    _, body = handler.received[0]
    assert body["status"] == "finished" and sorted(body["imaged"]) == ["A1", "A2", "B3"]
    assert body["report"].startswith("selfcam report --night 2026-12-04")


@pytest.mark.parametrize(
    "table, expected",
    [
        (
            'email_to = ["lab@example.org"]\nwebhook_url = "ftp://x"\nretries = 99\n'
            'smtp_password_env = "A"\nsmtp_password_file = "b"\n',
            [
                "[notify] smtp_host: e-mail to ['lab@example.org'] needs smtp_host",
                "email_from",
                "[notify] webhook_url = 'ftp://x': must start with http:// or https://",
                "[notify] retries = 99: must be in 0..10",
                "not both",
            ],
        ),
        (
            'email_to = ["lab@example.org", "room 12"]\n',
            ["[notify] email_to = ['lab@example.org', 'room 12']: must be a list of e-mail addresses"],
        ),
    ],
)
def test_bad_notify_settings_name_their_keys(sim_site, table, expected):
    with_notify(sim_site, table)
    with pytest.raises(BadInput) as error:
        load_site(sim_site)
    text = "\n".join(str(p) for p in error.value.problems)
    for words in expected:
        assert words in text, text


def test_no_notify_table_sends_nothing(tmp_path):
    assert Notifier(NotifySettings(), tmp_path).notify(summary())
    assert not (tmp_path / OUTBOX).exists()


def test_env_password_is_never_written_to_the_outbox(tmp_path, monkeypatch):
    monkeypatch.setenv(PASSWORD_ENV, "s3cret")
    settings = NotifySettings(
        email_to=("lab@example.org",),
        email_from="s@example.org",
        smtp_host="127.0.0.1",
        smtp_port=9,
        smtp_password_env=PASSWORD_ENV,
        retries=0,
        timeout_s=2,
    )
    assert not Notifier(settings, tmp_path).notify(summary())
    kept = "".join(p.read_text() for p in (tmp_path / OUTBOX).glob("*.json"))
    assert "s3cret" not in kept and os.environ[PASSWORD_ENV] == "s3cret"
