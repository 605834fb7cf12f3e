"""GRBL 1.1's ``$N`` settings as the GRBL driver uses them: which values a site
may have it write (``[gimbal.settings]``), the checks on the driver's own
parameters, and where GRBL's ``$$`` disagrees with the site's limits, steps and
homing (what ``selfcam rig check`` prints)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from rig.gimbals.base import GimbalLimits, StepSize
from validation.problems import BadInput, Problem

MAX_STEP_RATE_HZ = 30000  # GRBL refuses rates that step an axis faster (error:12)


@dataclass(frozen=True)
class SettingRule:
    """What one GRBL 1.1 ``$N`` setting means and which values this driver lets
    a site write (GRBL's own range, narrowed where the driver depends on it)."""

    meaning: str
    low: float
    high: float = math.inf
    whole: bool = False
    above_low: bool = False  # the value must be strictly above ``low``

    def problem(self, value: float) -> str | None:
        fits = (value > self.low if self.above_low else value >= self.low) and value <= self.high
        if fits and (not self.whole or float(value).is_integer()):
            return None
        return f"{self.meaning}: must be {self.allowed()}"

    def allowed(self) -> str:
        kind = "a whole number" if self.whole else "a number"
        if self.low == self.high:
            return f"{self.low:g}"
        if self.high == math.inf:
            return f"{kind} {'above' if self.above_low else 'of at least'} {self.low:g}"
        return f"{kind} from {self.low:g} to {self.high:g}"


def _flag(meaning: str) -> SettingRule:
    return SettingRule(meaning + " (0 or 1)", 0, 1, whole=True)


def _mask(meaning: str) -> SettingRule:
    return SettingRule(meaning + " (a bit mask: 1 = X/pan, 2 = Y/tilt, 4 = Z)", 0, 7, whole=True)


def _rate(meaning: str) -> SettingRule:
    return SettingRule(meaning, 0, above_low=True)


# The settings a site may have the driver write ([gimbal.settings]). $100/$101 are
# not among them: the driver writes them from the site's step sizes.
GRBL_SETTINGS: dict[int, SettingRule] = {
    0: SettingRule("step pulse, microseconds", 3, 255, whole=True),
    1: SettingRule("step idle delay, milliseconds (255 keeps the motors energised)", 0, 255, whole=True),
    2: _mask("step pulse invert"),
    3: _mask("direction invert"),
    4: _flag("step enable invert"),
    5: _flag("limit pins invert"),
    6: _flag("probe pin invert"),
    10: SettingRule("status report mask (1 = MPos instead of WPos, 2 = buffer state)", 0, 3, whole=True),
    11: _rate("junction deviation, degrees"),
    12: _rate("arc tolerance, degrees"),
    13: SettingRule("report in inches: the driver counts GRBL's mm as degrees, so it must stay 0", 0, 0, whole=True),
    20: _flag("soft limits (needs $22=1)"),
    21: _flag("hard limits"),
    22: _flag("homing cycle"),
    23: _mask("homing direction invert"),
    24: _rate("homing locate feed, degrees/min"),
    25: _rate("homing seek rate, degrees/min"),
    26: SettingRule("homing switch debounce, milliseconds", 0, 65535, whole=True),
    27: SettingRule("homing pull-off, degrees", 0),
    30: SettingRule("maximum spindle speed, RPM", 0),
    31: SettingRule("minimum spindle speed, RPM", 0),
    32: _flag("laser mode"),
    102: _rate("Z steps per unit"),
    110: _rate("pan maximum rate, degrees/min"),
    111: _rate("tilt maximum rate, degrees/min"),
    112: _rate("Z maximum rate, units/min"),
    120: _rate("pan acceleration, degrees/s²"),
    121: _rate("tilt acceleration, degrees/s²"),
    122: _rate("Z acceleration, units/s²"),
    130: _rate("pan maximum travel, degrees"),
    131: _rate("tilt maximum travel, degrees"),
    132: _rate("Z maximum travel, units"),
}
STEP_SETTINGS = {100: "pan_step_deg", 101: "tilt_step_deg"}


def setting_problem(key: int, value: float) -> str | None:
    """What is wrong with writing ``$key=value`` from a site config, or None."""
    if key in STEP_SETTINGS:
        return (
            f"${key} (steps per degree) follows the site's {STEP_SETTINGS[key]}: set that instead "
            f"(degrees per step = 1 / ${key})"
        )
    rule = GRBL_SETTINGS.get(key)
    if rule is None:
        return f"${key} is not a GRBL 1.1 setting the driver writes; allowed: " + ", ".join(
            f"${k}" for k in GRBL_SETTINGS
        )
    return rule.problem(value)


def step_rate_problem(key: int, value: float, steps: StepSize) -> str | None:
    """$110/$111 with the site's step sizes must stay under GRBL's 30 kHz step rate."""
    step = {110: steps.pan, 111: steps.tilt}.get(key)
    if step is None or value / 60.0 / step <= MAX_STEP_RATE_HZ:
        return None
    return (
        f"{value:g} degrees/min at {step:g} degrees per step is {value / 60.0 / step:.0f} steps/s, above "
        f"GRBL's {MAX_STEP_RATE_HZ} (it would answer error:12): at most {MAX_STEP_RATE_HZ * 60 * step:.0f}"
    )


@dataclass(frozen=True)
class Disagreement:
    """GRBL's settings contradict one of the driver's (the site's) parameters:
    ``key`` names that parameter, ``message`` the ``$`` line or value that fixes it."""

    key: str
    value: object
    message: str


def settings_disagreements(
    settings: Mapping[int, float], limits: GimbalLimits, steps: StepSize, homing: bool, wco: tuple[float, ...]
) -> list[Disagreement]:
    """Where GRBL's ``$$`` disagrees with the site: steps per degree, reporting
    units, homing, and GRBL's own travel against the site's limits."""
    found = [
        _step_disagreement(settings, key, axis, step)
        for key, axis, step in ((100, "pan", steps.pan), (101, "tilt", steps.tilt))
    ]
    if settings.get(13):
        found.append(
            Disagreement(
                "settings",
                "$13=1",
                "GRBL reports in inches ($13=1) but the driver reads its reports as degrees: send $13=0",
            )
        )
    if settings.get(22) and not homing:
        found.append(
            Disagreement(
                "homing",
                False,
                "GRBL's homing is on ($22=1), so it starts locked and counts its "
                "machine position from wherever the head was at power-up, but the site does not "
                "home: set homing = true, or send $22=0 (and $20=0)",
            )
        )
    if settings.get(20) and not homing:
        found.append(
            Disagreement(
                "homing",
                False,
                "GRBL's soft limits ($20=1) are measured from the homing switches, "
                "but the site does not home, so they fence an arbitrary range: send $20=0, or set "
                "homing = true",
            )
        )
    if settings.get(20) and homing:
        for axis, index in (("pan", 0), ("tilt", 1)):
            found.extend(_travel_disagreements(settings, limits, axis, index, wco[index]))
    return [d for d in found if d is not None]


def _step_disagreement(settings: Mapping[int, float], key: int, axis: str, step: float) -> Disagreement | None:
    wanted = 1.0 / step
    if math.isclose(settings.get(key, math.nan), wanted, rel_tol=1e-3):
        return None
    return Disagreement(
        f"{axis}_step_deg",
        step,
        f"GRBL's ${key} = {settings.get(key)} steps per degree, but "
        f"{axis}_step_deg = {step:g} means {wanted:.3f}: send ${key}={wanted:.3f} (the driver writes "
        "it at every connect; if it does not stay, GRBL's EEPROM write failed)",
    )


def _travel_disagreements(
    settings: Mapping[int, float], limits: GimbalLimits, axis: str, index: int, offset: float
) -> list[Disagreement]:
    """GRBL's soft limits allow machine positions -$13x..0, i.e. work positions
    -$13x - WCO .. -WCO. The end the head homes towards is the switch: only the
    site's limit (or $23, if the switch is on the other side) can move it; the
    far end moves with $13x."""
    travel_key, bit = 130 + index, 1 << index
    travel = settings.get(travel_key, 0.0)
    low, high = -travel - offset, -offset
    towards_minus = bool(int(settings.get(23, 0)) & bit)
    site_low, site_high = getattr(limits, f"{axis}_min"), getattr(limits, f"{axis}_max")
    mask_flipped = int(settings.get(23, 0)) ^ bit
    found = []
    if site_high > high + 1e-3:
        fix = (
            f"send ${travel_key}={travel + site_high - high:.3f}"
            if towards_minus
            else f"lower {axis}_max to {high:.3f}, or, if the switch is at the other end, send $23={mask_flipped}"
        )
        found.append(
            Disagreement(
                f"{axis}_max",
                site_high,
                f"GRBL's soft limits ($20=1) stop {axis} at "
                f"{high:.3f}° (machine 0{'' if towards_minus else ', the homing switch side'}), "
                f"below {axis}_max: {fix}",
            )
        )
    if site_low < low - 1e-3:
        fix = (
            f"raise {axis}_min to {low:.3f}, or, if the switch is at the other end, send $23={mask_flipped}"
            if towards_minus
            else f"send ${travel_key}={travel + low - site_low:.3f}"
        )
        measured = ", from the homing switch" if towards_minus else ""
        found.append(
            Disagreement(
                f"{axis}_min",
                site_low,
                f"GRBL's soft limits ($20=1) stop {axis} at {low:.3f}° "
                f"(${travel_key} = {travel:g}° of travel{measured}), above {axis}_min: {fix}",
            )
        )
    return found


def check_parameters(
    port: str,
    baud: int,
    feed_rate: float,
    status_interval: float,
    homed_position: tuple[float, float] | None,
    settings: Mapping[int, float],
    steps: StepSize,
) -> None:
    problems = [
        Problem("gimbal", problem, key=f"settings.${key}", value=value)
        for key, value in settings.items()
        if (problem := setting_problem(key, value) or step_rate_problem(key, value, steps))
    ]
    if not port:
        problems.append(Problem("gimbal", "a serial port is required, e.g. /dev/ttyACM0", key="port", value=port))
    if baud <= 0:
        problems.append(Problem("gimbal", "GRBL 1.1 talks at 115200 baud", key="baud", value=baud))
    if not feed_rate > 0:
        problems.append(
            Problem(
                "gimbal", "the feed rate is in degrees per minute and must be > 0", key="feed_rate", value=feed_rate
            )
        )
    if not status_interval > 0:
        problems.append(
            Problem(
                "gimbal",
                "the status poll interval must be > 0 s (GRBL recommends >= 0.2 s)",
                key="status_interval",
                value=status_interval,
            )
        )
    if homed_position is not None and len(homed_position) != 2:
        problems.append(
            Problem("gimbal", "homed_position is [pan, tilt] in degrees", key="homed_position", value=homed_position)
        )
    if problems:
        raise BadInput(problems)
