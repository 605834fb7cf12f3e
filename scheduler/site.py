"""The site config: which rig backends a lab has, its limits, where captures go,
its timezone, the policy settings and the nightly schedule (TOML; see
``configs/site.example.toml``, which runs the simulated rig).
Relative paths in the file are relative to the file's own folder."""

from __future__ import annotations

import datetime as dt
import os
import zoneinfo
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from apscheduler.triggers.cron import CronTrigger

from rig.gimbal import GimbalLimits, StepSize
from rig.problems import ProblemList
from scheduler.tomlcheck import Field, KeyLines, check_table, in_range, one_of, read_toml, resolve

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


SCHEMA: dict[str, dict[str, Field]] = {
    "site": {
        "name": Field((str,), required=True),
        "rig_id": Field((str,), required=True),
        "timezone": Field((str,), required=True, check=_timezone_problem),
        "roster": Field((str,), default="roster.toml"),
        "output": Field((str,), default="captures"),
        "calibration": Field((str,), default="", allowed="a path to a calibration JSON, or \"\""),
        "min_free_mb": Field((int,), default=500, check=in_range(1, 10**7)),
        "state": Field((str,), default="", allowed="a folder for the service's job store, locks and log, "
                                                   "or \"\" for <output>/.selfcam"),
        "device_retries": Field((int,), default=3, check=in_range(0, 20)),
        "retry_backoff_s": Field((int, float), default=2.0, check=in_range(0.0, 600.0)),
        "stop_after_failed_plants": Field((int,), default=3, check=in_range(0, 10**6)),
        "max_wander_deg": Field((int, float), default=6.0, check=_positive),
    },
    "gimbal": {
        "backend": Field((str,), default="sim", check=one_of("sim", "grbl", "sketch")),
        "pan_min": Field((int, float), default=-90.0), "pan_max": Field((int, float), default=90.0),
        "tilt_min": Field((int, float), default=-80.0), "tilt_max": Field((int, float), default=20.0),
        "pan_step_deg": Field((int, float), default=0.107, check=_positive),
        "tilt_step_deg": Field((int, float), default=0.057, check=_positive),
        "port": Field((str,), default=""),
        "baud": Field((int,), default=115200, check=one_of(9600, 19200, 38400, 57600, 115200, 250000)),
        "feed_deg_per_min": Field((int, float), default=1800.0, check=_positive),
        "homing": Field((bool,), default=False),
    },
    "camera": {
        "backend": Field((str,), default="sim", check=one_of("sim", "opencv", "spinnaker")),
        "width": Field((int,), default=1920, check=in_range(16, 20000)),
        "height": Field((int,), default=1080, check=in_range(16, 20000)),
        "source": Field((str, int), default=0, allowed="a device index, a file path or a URL"),
        "exposure": Field((int, float), default=0.0, allowed="a number (0 = automatic)"),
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
        "name": Field((str,), default="classical", allowed="\"classical\", \"learned\" or a checkpoint path"),
        "max_steps": Field((int,), default=8, check=in_range(1, 100)),
        "conversion": Field((str,), default="ray", check=one_of("ray", "atan", "thesis")),
        "deadband_x": Field((int, float), default=1 / 60, check=in_range(0.0, 0.5)),
        "deadband_y": Field((int, float), default=1 / 30, check=in_range(0.0, 0.5)),
    },
    "schedule": {
        "hour": Field((int, str), default=22, allowed="an hour 0..23 or a cron expression",
                      check=_cron_problem("hour")),
        "minute": Field((int, str), default=0, allowed="a minute 0..59 or a cron expression",
                        check=_cron_problem("minute")),
        "day_of_week": Field((str,), default="*", check=_cron_problem("day_of_week")),
        "misfire_grace_hours": Field((int, float), default=6.0, check=in_range(0.0, 24.0)),
        "lock_wait_minutes": Field((int, float), default=30.0, check=in_range(0.0, 24 * 60.0)),
    },
}


@dataclass(frozen=True)
class Site:
    path: Path
    sections: dict[str, dict[str, Any]]

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.sections[section]

    @property
    def name(self) -> str:
        return self["site"]["name"]

    @property
    def rig_id(self) -> str:
        return self["site"]["rig_id"]

    @property
    def timezone(self) -> zoneinfo.ZoneInfo:
        return zoneinfo.ZoneInfo(self["site"]["timezone"])

    @property
    def roster_path(self) -> Path:
        return resolve(self.path, self["site"]["roster"])

    @property
    def output(self) -> Path:
        return resolve(self.path, self["site"]["output"])

    @property
    def calibration_path(self) -> Path | None:
        value = self["site"]["calibration"]
        return resolve(self.path, value) if value else None

    @property
    def limits(self) -> GimbalLimits:
        g = self["gimbal"]
        return GimbalLimits(float(g["pan_min"]), float(g["pan_max"]), float(g["tilt_min"]), float(g["tilt_max"]))

    @property
    def steps(self) -> StepSize:
        return StepSize(float(self["gimbal"]["pan_step_deg"]), float(self["gimbal"]["tilt_step_deg"]))

    @property
    def is_simulated(self) -> bool:
        return self["gimbal"]["backend"] == "sim" and self["camera"]["backend"] == "sim"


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
            problems.add(f"unknown section; allowed: {', '.join(f'[{s}]' for s in SCHEMA)}",
                         line=lines.table_line(name) or lines.key_line("", 0, name), key=name)
        elif not isinstance(value, dict):
            problems.add("must be a table", line=lines.key_line("", 0, name), key=name, value=value)
    for name, schema in SCHEMA.items():
        table = data.get(name, {})
        if name == "site" and "site" not in data:
            problems.add("missing the [site] table (name, rig_id, timezone)")
        sections[name] = check_table(table if isinstance(table, dict) else {}, schema, problems, lines, name,
                                     item=name)
    _check_cross_fields(sections, problems, lines)
    problems.raise_if_any()
    return Site(path, sections)


def _check_cross_fields(sections: dict[str, dict[str, Any]], problems: ProblemList, lines: KeyLines) -> None:
    g = sections["gimbal"]
    for axis in ("pan", "tilt"):
        low, high = g.get(f"{axis}_min"), g.get(f"{axis}_max")
        if low is not None and high is not None and low >= high:
            problems.add(f"{axis}_min must be below {axis}_max ({high})", line=lines.key_line("gimbal", 0, f"{axis}_min"),
                         item="gimbal", key=f"{axis}_min", value=low)
    if g.get("backend") in ("grbl", "sketch") and not g.get("port"):
        problems.add(f"the {g['backend']} gimbal needs a serial port, e.g. port = \"/dev/ttyACM0\"",
                     line=lines.table_line("gimbal"), item="gimbal", key="port")
    backends = (g.get("backend"), sections["camera"].get("backend"))
    if None not in backends and (backends[0] == "sim") != (backends[1] == "sim"):
        problems.add("the simulated gimbal and the simulated camera go together: set both backends to \"sim\" "
                     "or neither", line=lines.key_line("camera", 0, "backend"), item="camera", key="backend",
                     value=sections["camera"].get("backend"))
