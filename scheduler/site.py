"""The site config: which rig backends a lab has, its limits, where captures go,
its timezone, the policy settings and the nightly schedule (TOML; see
``configs/site.example.toml``, which runs the simulated rig).
Relative paths in the file are relative to the file's own folder."""

from __future__ import annotations

import datetime as dt
import os
import zoneinfo
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from apscheduler.triggers.cron import CronTrigger

from rig.gimbals.base import GimbalLimits, StepSize
from rig.gimbals.grbl_settings import setting_problem, step_rate_problem
from validation.problems import ProblemList
from validation.toml import Field, KeyLines, check_table, in_range, one_of, read_toml, resolve

DEFAULT_SITE = Path("configs/site.toml")
EXAMPLE_SITE = Path("configs/site.example.toml")


def _parses(parse: Callable[[str], object], allowed: str) -> Callable[[str], str | None]:
    """A check that a string value parses; ``allowed`` says what it must be."""

    def check(value: str) -> str | None:
        try:
            parse(value)
        except (ValueError, KeyError):  # zoneinfo's "not found" is a KeyError
            return f"must be {allowed}"
        return None

    return check


_timezone_problem = _parses(zoneinfo.ZoneInfo, "an IANA timezone name such as 'Europe/London' or 'UTC'")
_date_problem = _parses(dt.date.fromisoformat, "a date written YYYY-MM-DD")
_time_problem = _parses(dt.time.fromisoformat, "a time of day written HH:MM")


def _cron_problem(field: str) -> Callable[[object], str | None]:
    """A check that a value is a valid APScheduler cron expression for ``field``."""

    def check(value: object) -> str | None:
        try:
            CronTrigger(**{field: value}, timezone="UTC")
        except ValueError as error:
            return f"must be a cron expression for {field} ({error})"
        return None

    return check


def _positive(value: float) -> str | None:
    return None if value > 0 else "must be greater than 0"


def _addresses(value: list) -> str | None:
    bad = [v for v in value if not isinstance(v, str) or "@" not in v]
    return f'must be a list of e-mail addresses such as ["lab@example.org"]; not: {bad}' if bad else None


def _hex_bytes(value: str) -> str | None:
    try:
        return None if bytes.fromhex(value.replace(" ", "")) else "must name at least one byte"
    except ValueError:
        return 'must be bytes in hexadecimal, such as "A0 01 01 A2"'


def _web_address(value: str) -> str | None:
    return None if not value or value.startswith(("http://", "https://")) else "must start with http:// or https://"


SCHEMA: dict[str, dict[str, Field]] = {
    "site": {
        "name": Field((str,), required=True),
        "rig_id": Field((str,), required=True),
        "timezone": Field((str,), required=True, check=_timezone_problem),
        "roster": Field((str,), default="roster.toml"),
        "output": Field((str,), default="captures"),
        "calibration": Field((str,), default="", allowed='a path to a calibration JSON, or ""'),
        "min_free_mb": Field((int,), default=500, check=in_range(1, 10**7)),
        "state": Field(
            (str,),
            default="",
            allowed='a folder for the service\'s job store, locks and log, or "" for <output>/.selfcam',
        ),
        "device_retries": Field((int,), default=3, check=in_range(0, 20)),
        "retry_backoff_s": Field((int, float), default=2.0, check=in_range(0.0, 600.0)),
        "stop_after_failed_plants": Field((int,), default=3, check=in_range(0, 10**6)),
        "max_wander_deg": Field((int, float), default=6.0, check=_positive),
    },
    "gimbal": {
        "backend": Field((str,), default="sim", check=one_of("sim", "grbl", "sketch")),
        "pan_min": Field((int, float), default=-90.0),
        "pan_max": Field((int, float), default=90.0),
        "tilt_min": Field((int, float), default=-80.0),
        "tilt_max": Field((int, float), default=20.0),
        "pan_step_deg": Field((int, float), default=0.107, check=_positive),
        "tilt_step_deg": Field((int, float), default=0.057, check=_positive),
        "port": Field((str,), default=""),
        "baud": Field((int,), default=115200, check=one_of(9600, 19200, 38400, 57600, 115200, 250000)),
        "feed_deg_per_min": Field((int, float), default=1800.0, check=_positive),
        "homing": Field((bool,), default=False),
        "settings": Field(
            (dict,), default={}, allowed="a table of GRBL settings, [gimbal.settings] with lines such as 110 = 1800"
        ),
    },
    "camera": {
        "backend": Field((str,), default="sim", check=one_of("sim", "opencv", "spinnaker")),
        "width": Field((int,), default=1920, check=in_range(16, 20000)),
        "height": Field((int,), default=1080, check=in_range(16, 20000)),
        "source": Field((str, int), default=0, allowed="a device index, a file path or a URL"),
        "exposure": Field((int, float), default=0.0, allowed="a number (0 = automatic)"),
        "save_upsampled": Field((bool,), default=False),
    },
    "sim": {
        "seed": Field((int,), default=7),
        "planted": Field((str,), default="2026-12-01", check=_date_problem),
        "focal_px": Field((int, float), default=4800.0, check=_positive),
        "rig_height_m": Field((int, float), default=0.7, check=_positive),
        "cluttered": Field((bool,), default=True),
        "world": Field((str,), default="procedural", check=one_of("procedural", "photo")),
        "start": Field((str,), default="22:00", check=_time_problem),
    },
    "policy": {
        "name": Field((str,), default="classical", allowed='"classical", "learned" or a checkpoint path'),
        "max_steps": Field((int,), default=8, check=in_range(1, 100)),
        "conversion": Field((str,), default="ray", check=one_of("ray", "atan", "thesis")),
        "deadband_x": Field((int, float), default=1 / 60, check=in_range(0.0, 0.5)),
        "deadband_y": Field((int, float), default=1 / 30, check=in_range(0.0, 0.5)),
    },
    "lights": {
        "switch": Field(
            (str,),
            default="none",
            check=one_of("none", "gimbal", "relay"),
            allowed='"none", "gimbal" (the board\'s coolant/lamp output) or "relay"',
        ),
        "settle_s": Field((int, float), default=2.0, check=in_range(0.0, 600.0)),
        "dark_level": Field((int, float), default=20.0, check=in_range(0.0, 255.0)),
        "retry_settle_s": Field((int, float), default=10.0, check=in_range(0.0, 3600.0)),
        "relay_port": Field((str,), default=""),
        "relay_baud": Field((int,), default=9600, check=one_of(1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)),
        "relay_on": Field((str,), default="A0 01 01 A2", check=_hex_bytes),
        "relay_off": Field((str,), default="A0 01 00 A1", check=_hex_bytes),
    },
    "notify": {
        "email_to": Field((list,), default=[], check=_addresses),
        "email_from": Field((str,), default=""),
        "smtp_host": Field((str,), default=""),
        "smtp_port": Field((int,), default=587, check=in_range(1, 65535)),
        "smtp_user": Field((str,), default=""),
        "smtp_password_env": Field((str,), default="", allowed="the name of an environment variable"),
        "smtp_password_file": Field((str,), default="", allowed="a path to a file only the service user can read"),
        "smtp_ca_file": Field((str,), default="", allowed='a path to a CA certificate (PEM), or ""'),
        "webhook_url": Field((str,), default="", check=_web_address),
        "retries": Field((int,), default=3, check=in_range(0, 10)),
        "backoff_s": Field((int, float), default=5.0, check=in_range(0.0, 3600.0)),
        "timeout_s": Field((int, float), default=10.0, check=_positive),
    },
    "geometry": {
        "camera_height_m": Field(
            (int, float),
            default=0.0,
            check=in_range(0.0, 100.0),
            allowed="the camera's centre above the plane the plants' leaves lie in, in metres (0: not measured)",
        ),
    },
    "flywheel": {
        "keep_pairs": Field((bool,), default=False),
        "pairs_max_mb": Field((int,), default=2000, check=in_range(1, 10**7)),
        "pairs_width": Field((int,), default=320, check=in_range(64, 4096)),
        "enabled": Field((bool,), default=False),
        "budget_minutes": Field((int, float), default=30.0, check=in_range(1.0, 24 * 60.0)),
        "replay_labels": Field((str,), default="", allowed='a labels CSV of simulated data, or "" (one is made once)'),
        "replay_share": Field((int, float), default=0.5, check=in_range(0.0, 0.95)),
        "min_pairs": Field((int,), default=50, check=in_range(1, 10**7)),
        "margin_minutes": Field((int, float), default=15.0, check=in_range(0.0, 24 * 60.0)),
    },
    "schedule": {
        "hour": Field(
            (int, str), default=22, allowed="an hour 0..23 or a cron expression", check=_cron_problem("hour")
        ),
        "minute": Field(
            (int, str), default=0, allowed="a minute 0..59 or a cron expression", check=_cron_problem("minute")
        ),
        "day_of_week": Field((str,), default="*", check=_cron_problem("day_of_week")),
        "misfire_grace_hours": Field((int, float), default=6.0, check=in_range(0.0, 24.0)),
        "lock_wait_minutes": Field((int, float), default=30.0, check=in_range(0.0, 24 * 60.0)),
    },
}


@dataclass(frozen=True)
class SiteSection:
    """[site]: who the lab and rig are, where captures and state go, how hard a night tries."""

    name: str
    rig_id: str
    timezone: str
    roster: str
    output: str
    calibration: str
    min_free_mb: int
    state: str
    device_retries: int
    retry_backoff_s: float
    stop_after_failed_plants: int
    max_wander_deg: float


@dataclass(frozen=True)
class GimbalSection:
    """[gimbal]: the backend, its soft limits and step sizes, its port and, for
    GRBL, the ``$N`` settings the driver writes (``settings``, by setting number)."""

    backend: str
    pan_min: float
    pan_max: float
    tilt_min: float
    tilt_max: float
    pan_step_deg: float
    tilt_step_deg: float
    port: str
    baud: int
    feed_deg_per_min: float
    homing: bool
    settings: dict[int, float]


@dataclass(frozen=True)
class CameraSection:
    """[camera]: the backend, the frame size, its source (device, file, URL), exposure (0: automatic),
    and whether saved images are the policy's upsampled view instead of the camera's own pixels."""

    backend: str
    width: int
    height: int
    source: int | str
    exposure: float
    save_upsampled: bool


@dataclass(frozen=True)
class SimSection:
    """[sim]: the simulated bench (seed, planting date, optics, clutter, the night's start, the kind
    of world). ``plant_sources`` is no key of the file: only benchmarks set it, to image the photo
    world's test-only plants."""

    seed: int
    planted: str
    focal_px: float
    rig_height_m: float
    cluttered: bool
    start: str
    world: str
    plant_sources: str = "train"


@dataclass(frozen=True)
class PolicySection:
    """[policy]: which policy, how many steps, the offset-to-degrees conversion, the dead-bands."""

    name: str
    max_steps: int
    conversion: str
    deadband_x: float
    deadband_y: float


@dataclass(frozen=True)
class LightsSection:
    """[lights]: how the lamp is switched, how long it settles, what counts as too dark; the relay's port and bytes."""

    switch: str
    settle_s: float
    dark_level: float
    retry_settle_s: float
    relay_port: str
    relay_baud: int
    relay_on: str
    relay_off: str


@dataclass(frozen=True)
class NotifySection:
    """[notify]: who hears about a night, by e-mail or webhook, and how hard sending tries."""

    email_to: tuple[str, ...]
    email_from: str
    smtp_host: str
    smtp_port: int
    smtp_user: str
    smtp_password_env: str
    smtp_password_file: str
    smtp_ca_file: str
    webhook_url: str
    retries: int
    backoff_s: float
    timeout_s: float


@dataclass(frozen=True)
class GeometrySection:
    """[geometry]: where the camera is above the plants, to turn plant pixels into mm² (0: not measured)."""

    camera_height_m: float


@dataclass(frozen=True)
class FlywheelSection:
    """[flywheel]: keeping each plant's move frames as labelled pairs (how much disk, at what width),
    and fine-tuning the learned policy on them after the night (time budget, simulated replay share,
    the fewest pairs worth a fine-tune, how long before the next night it must stop)."""

    keep_pairs: bool
    pairs_max_mb: int
    pairs_width: int
    enabled: bool
    budget_minutes: float
    replay_labels: str
    replay_share: float
    min_pairs: int
    margin_minutes: float


@dataclass(frozen=True)
class ScheduleSection:
    """[schedule]: when the service starts a night (cron fields), how late it may start, how long it
    waits for the rig."""

    hour: int | str
    minute: int | str
    day_of_week: str
    misfire_grace_hours: float
    lock_wait_minutes: float


SECTIONS: dict[str, type] = {
    "site": SiteSection,
    "gimbal": GimbalSection,
    "camera": CameraSection,
    "sim": SimSection,
    "policy": PolicySection,
    "lights": LightsSection,
    "notify": NotifySection,
    "geometry": GeometrySection,
    "flywheel": FlywheelSection,
    "schedule": ScheduleSection,
}


def _section(kind: type, table: dict[str, Any]) -> Any:
    """A checked table as its section: numbers the schema lets be int or float become floats."""
    return kind(**{f.name: _typed(f.type, table[f.name]) for f in fields(kind) if f.name in table})


def _typed(annotation: object, value: Any) -> Any:
    """``annotation`` is the field's type as written (this module postpones annotations)."""
    if annotation == "float":
        return float(value)
    if annotation == "tuple[str, ...]":
        return tuple(value)
    if annotation == "dict[int, float]":
        return {_setting_number(key): float(number) for key, number in value.items()}
    return value


@dataclass(frozen=True)
class Site:
    path: Path
    site: SiteSection
    gimbal: GimbalSection
    camera: CameraSection
    sim: SimSection
    policy: PolicySection
    lights: LightsSection
    notify: NotifySection
    geometry: GeometrySection
    flywheel: FlywheelSection
    schedule: ScheduleSection

    @property
    def name(self) -> str:
        return self.site.name

    @property
    def rig_id(self) -> str:
        return self.site.rig_id

    @property
    def timezone(self) -> zoneinfo.ZoneInfo:
        return zoneinfo.ZoneInfo(self.site.timezone)

    @property
    def roster_path(self) -> Path:
        return resolve(self.path, self.site.roster)

    @property
    def output(self) -> Path:
        return resolve(self.path, self.site.output)

    @property
    def calibration_path(self) -> Path | None:
        return resolve(self.path, self.site.calibration) if self.site.calibration else None

    @property
    def limits(self) -> GimbalLimits:
        g = self.gimbal
        return GimbalLimits(g.pan_min, g.pan_max, g.tilt_min, g.tilt_max)

    @property
    def steps(self) -> StepSize:
        return StepSize(self.gimbal.pan_step_deg, self.gimbal.tilt_step_deg)

    @property
    def is_simulated(self) -> bool:
        return self.gimbal.backend == "sim" and self.camera.backend == "sim"

    @property
    def camera_height_m(self) -> float | None:
        """[geometry] camera_height_m; on a simulated rig that is not given, the simulated camera's height."""
        if self.geometry.camera_height_m > 0:
            return self.geometry.camera_height_m
        return self.sim.rig_height_m if self.is_simulated else None


def default_site_path() -> Path:
    """$SELFCAM_SITE, else configs/site.toml, else the simulated example."""
    if os.environ.get("SELFCAM_SITE"):
        return Path(os.environ["SELFCAM_SITE"])
    return DEFAULT_SITE if DEFAULT_SITE.exists() else EXAMPLE_SITE


def load_site(path: str | Path | None = None) -> Site:
    path = Path(path) if path else default_site_path()
    data, text = read_toml(path)
    problems = ProblemList(str(path))
    lines = KeyLines(text)
    sections = {}
    for name, value in data.items():
        if name not in SCHEMA:
            problems.add(
                f"unknown section; allowed: {', '.join(f'[{s}]' for s in SCHEMA)}",
                line=lines.table_line(name) or lines.key_line("", 0, name),
                key=name,
            )
        elif not isinstance(value, dict):
            problems.add("must be a table", line=lines.key_line("", 0, name), key=name, value=value)
    for name, schema in SCHEMA.items():
        table = data.get(name, {})
        if name == "site" and "site" not in data:
            problems.add("missing the [site] table (name, rig_id, timezone)")
        sections[name] = check_table(table if isinstance(table, dict) else {}, schema, problems, lines, name, item=name)
    _check_cross_fields(sections, problems, lines)
    problems.raise_if_any()
    return Site(path, **{name: _section(kind, sections[name]) for name, kind in SECTIONS.items()})


def _setting_number(key: str) -> int:
    """A [gimbal.settings] key: GRBL's setting number, written 110 or "$110"."""
    return int(key.removeprefix("$"))


def _check_grbl_settings(gimbal: dict[str, Any], problems: ProblemList, lines: KeyLines) -> None:
    """Each key a setting the driver may write, each value what GRBL and the
    driver accept; $20 = 1 needs homing on; rates GRBL can step at these step sizes."""
    settings = gimbal.get("settings") or {}
    if settings and gimbal.get("backend") == "sketch":
        problems.add(
            'GRBL settings are for backend = "grbl"; the sketch takes its limits and motion from the '
            "site's other keys",
            line=lines.table_line("gimbal.settings"),
            item="gimbal.settings",
        )
    steps = StepSize(float(gimbal.get("pan_step_deg") or 0.107), float(gimbal.get("tilt_step_deg") or 0.057))
    numbers = {}
    for key, value in settings.items():
        line = lines.key_line("gimbal.settings", 0, key)
        if not key.removeprefix("$").isdigit():
            problems.add(
                "keys are GRBL setting numbers, e.g. 110 = 1800 for $110",
                line=line,
                item="gimbal.settings",
                key=key,
                value=value,
            )
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.add(
                "must be a number (GRBL's settings are numbers; write true/false as 1/0)",
                line=line,
                item="gimbal.settings",
                key=key,
                value=value,
            )
        elif problem := (
            setting_problem(_setting_number(key), value) or step_rate_problem(_setting_number(key), value, steps)
        ):
            problems.add(problem, line=line, item="gimbal.settings", key=key, value=value)
        else:
            numbers[_setting_number(key)] = value
    if numbers.get(20) == 1 and (numbers.get(22) == 0 or gimbal.get("homing") is False):
        problems.add(
            "GRBL's soft limits count from the homing switches: $20 = 1 needs homing = true and $22 = 1",
            line=lines.table_line("gimbal.settings"),
            item="gimbal.settings",
            key="20",
            value=1,
        )
    if numbers.get(22) == 0 and gimbal.get("homing"):
        problems.add(
            "homing = true needs GRBL's homing cycle: set 22 = 1 or homing = false",
            line=lines.table_line("gimbal.settings"),
            item="gimbal.settings",
            key="22",
            value=0,
        )


def _check_cross_fields(sections: dict[str, dict[str, Any]], problems: ProblemList, lines: KeyLines) -> None:
    g = sections["gimbal"]
    _check_grbl_settings(g, problems, lines)
    for axis in ("pan", "tilt"):
        low, high = g.get(f"{axis}_min"), g.get(f"{axis}_max")
        if low is not None and high is not None and low >= high:
            problems.add(
                f"{axis}_min must be below {axis}_max ({high})",
                line=lines.key_line("gimbal", 0, f"{axis}_min"),
                item="gimbal",
                key=f"{axis}_min",
                value=low,
            )
    if g.get("backend") in ("grbl", "sketch") and not g.get("port"):
        problems.add(
            f'the {g["backend"]} gimbal needs a serial port, e.g. port = "/dev/ttyACM0"',
            line=lines.table_line("gimbal"),
            item="gimbal",
            key="port",
        )
    _check_notify(sections["notify"], problems, lines)
    if sections["lights"].get("switch") == "relay" and not sections["lights"].get("relay_port"):
        problems.add(
            'a relay lamp needs its serial port, e.g. relay_port = "/dev/ttyUSB0"',
            line=lines.table_line("lights"),
            item="lights",
            key="relay_port",
        )
    backends = (g.get("backend"), sections["camera"].get("backend"))
    if None not in backends and (backends[0] == "sim") != (backends[1] == "sim"):
        problems.add(
            'the simulated gimbal and the simulated camera go together: set both backends to "sim" or neither',
            line=lines.key_line("camera", 0, "backend"),
            item="camera",
            key="backend",
            value=sections["camera"].get("backend"),
        )


def _check_notify(notify: dict[str, Any], problems: ProblemList, lines: KeyLines) -> None:
    """E-mail needs a server and a sender; a password file must be its owner's alone."""
    if notify.get("email_to"):
        for key in ("smtp_host", "email_from"):
            if not notify.get(key):
                problems.add(
                    f"e-mail to {notify['email_to']} needs {key}",
                    line=lines.table_line("notify"),
                    item="notify",
                    key=key,
                )
    if notify.get("smtp_password_env") and notify.get("smtp_password_file"):
        problems.add(
            "give the SMTP password by smtp_password_env or by smtp_password_file, not both",
            line=lines.key_line("notify", 0, "smtp_password_file"),
            item="notify",
            key="smtp_password_file",
        )
