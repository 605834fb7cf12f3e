"""The lamp around a night: on before the first plant, with a settle time and
a check that the first frame is bright enough; off after the last plant and
on any stop; and off at the service's start, should a crash have left it on.

A frame too dark to image gets one more try after a longer settle (a lamp
that warms up slowly); then the night stops with the reason, and every plant
is recorded as not tried, as for a dead device.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.gimbals.base import GimbalError
from rig.lights import Lights, LightsError, NoLamp
from rig.rig import Rig
from scheduler.locks import RIG_LOCK, Busy, exclusive
from scheduler.rigs import lamp_only
from scheduler.site import Site
from validation.problems import BadInput

log = logging.getLogger("selfcam.lights")


@dataclass(frozen=True)
class LightSettings:
    switched: bool  # False: selfcam does not switch the lamp (the [lights] switch is "none")
    settle_s: float
    retry_settle_s: float
    dark_level: float  # mean brightness (0..255) below which a frame is too dark to image

    @classmethod
    def of(cls, site: Site) -> LightSettings:
        lights = site.lights
        return cls(
            switched=lights.switch != "none",
            settle_s=lights.settle_s,
            retry_settle_s=lights.retry_settle_s,
            dark_level=lights.dark_level,
        )


def mean_brightness(frame_bgr: np.ndarray) -> float:
    return float(frame_bgr.mean())


def light_the_bench(lights: Lights, rig: Rig, settings: LightSettings) -> str:
    """Switch the lamp on and wait for it; "" when the first frame is bright
    enough, else why the night cannot be imaged."""
    if not settings.switched:
        return ""
    try:
        lights.switch(True)
    except LightsError as error:
        return f"the lamp could not be switched on: {error}"
    log.info("lamp on (%s); settling %.1f s", lights.name, settings.settle_s)
    for settle in (settings.settle_s, settings.retry_settle_s):
        rig.clock.sleep(settle)
        brightness = mean_brightness(rig.frame())
        if brightness >= settings.dark_level:
            return ""
        log.warning(
            "the first frame is too dark (mean %.1f < dark_level %.1f) %.1f s after the lamp went on",
            brightness,
            settings.dark_level,
            settle,
        )
    return (
        f"the first frame stayed too dark (mean brightness {brightness:.1f} < dark_level "
        f"{settings.dark_level:g}) {settings.settle_s:g} s and again {settings.retry_settle_s:g} s after "
        f"the lamp ({lights.name}) was switched on: check the lamp and its wiring"
    )


def switch_off(lights: Lights) -> None:
    """Off, whatever happened in the night; a lamp that cannot be switched is logged."""
    if isinstance(lights, NoLamp):
        return
    try:
        lights.switch(False)
        log.info("lamp off (%s)", lights.name)
    except Exception as error:  # the night is over either way: say it, never raise over its outcome
        log.error("the lamp could not be switched off (%s): %s: %s", lights.name, type(error).__name__, error)


def lamp_off_at_start(site: Site, state: Path) -> None:
    """A crash (a power cut, SIGKILL) may have left the lamp on: switch it off,
    unless a night holds the rig (its lamp is its own)."""
    if not LightSettings.of(site).switched or site.is_simulated:
        return
    try:
        with exclusive(state / RIG_LOCK, "lamp off at the service's start"), lamp_only(site) as lights:
            switch_off(lights)
    except Busy:
        log.info("a night holds the rig: its lamp stays as the night has it")
    except (GimbalError, LightsError, BadInput, OSError) as error:
        log.error("could not switch the lamp off at start: %s: %s", type(error).__name__, error)
