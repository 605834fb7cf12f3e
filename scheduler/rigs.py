"""Building the rig a site config describes: its camera, gimbal and zoom, the
clock they share, the calibration that turns pixel offsets into degrees, and
the lamp that lights the bench."""

from __future__ import annotations

import contextlib
import datetime as dt
from collections.abc import Iterator
from dataclasses import dataclass, field

from rig.calibration.model import Calibration
from rig.cameras import Camera
from rig.clock import SimClock, WallClock
from rig.gimbals.base import Gimbal
from rig.lights import BoardLamp, Lights, NoLamp, SerialRelay, parse_hex_bytes
from rig.rig import Rig
from rig.sim.devices import SimCamera, SimGimbal, SimLamp, SimZoom
from rig.sim.world import World, WorldConfig
from rig.zoom import DigitalZoom
from scheduler.roster import Roster
from scheduler.site import Site
from validation.problems import bad_input


@dataclass
class BuiltRig:
    rig: Rig
    calibration: Calibration | None  # None only when asked for a rig without one (to calibrate it)
    simulated: bool
    lights: Lights = field(default_factory=NoLamp)

    def close(self) -> None:
        """The lamp's own port first: a board lamp goes with the gimbal."""
        try:
            self.lights.close()
        finally:
            self.rig.close()


def build_rig(site: Site, roster: Roster, day: int, require_calibration: bool = True) -> BuiltRig:
    """The site's rig, connected. A real rig needs its calibration (from
    `selfcam calibrate --site`) unless ``require_calibration`` is False."""
    if site.is_simulated:
        built = _simulated(site, roster, day)
    else:
        built = _real(site, require_calibration)
    try:
        if built.calibration is not None:
            built.calibration.check_resolution(*built.rig.camera.resolution)
        built.lights = build_lights(site, built.rig.gimbal)
    except BaseException:
        built.rig.close()
        raise
    return built


@contextlib.contextmanager
def lamp_only(site: Site) -> Iterator[Lights]:
    """The site's lamp without the camera (to switch it off after a crash, or
    by hand): the gimbal is opened only when the lamp is on its board. A
    simulated lamp lives as long as its night, so it has nothing to switch."""
    gimbal = _real_gimbal(site) if site.lights.switch == "gimbal" and not site.is_simulated else None
    try:
        lights = build_lights(site, gimbal) if gimbal is not None or site.lights.switch == "relay" else NoLamp()
        try:
            yield lights
        finally:
            lights.close()
    finally:
        if gimbal is not None:
            gimbal.close()


def build_lights(site: Site, gimbal: Gimbal | None) -> Lights:
    """The lamp the site's [lights] table describes."""
    lights = site.lights
    if lights.switch == "gimbal":
        return BoardLamp(gimbal)
    if lights.switch == "relay":
        return SerialRelay(
            lights.relay_port,
            parse_hex_bytes(lights.relay_on),
            parse_hex_bytes(lights.relay_off),
            baud=lights.relay_baud,
        )
    return NoLamp()


def site_calibration(site: Site) -> Calibration:
    """The site's calibration file; a simulated rig without one images through
    the ideal pinhole of its [sim] optics; a real rig without one is bad input."""
    if site.calibration_path:
        return Calibration.load(site.calibration_path)
    if site.is_simulated:
        return Calibration.ideal(site.camera.width, site.camera.height, site.sim.focal_px, rig_id=site.rig_id)
    raise bad_input(
        site.path,
        "a real rig needs its calibration: run `selfcam calibrate --site "
        f'{site.path}` and set calibration = "<file>.json"',
        item="site",
        key="calibration",
    )


def _real(site: Site, require_calibration: bool) -> BuiltRig:
    calibration = site_calibration(site) if require_calibration or site.calibration_path else None
    clock = WallClock()
    gimbal = _real_gimbal(site)
    try:
        camera = _real_camera(site, clock)
    except BaseException:
        gimbal.close()
        raise
    return BuiltRig(Rig(camera, gimbal, DigitalZoom(), clock), calibration, simulated=False)


def _real_gimbal(site: Site) -> Gimbal:
    g = site.gimbal
    if g.backend == "grbl":
        from rig.gimbals.grbl import GrblGimbal

        return GrblGimbal(
            g.port,
            baud=g.baud,
            limits=site.limits,
            steps=site.steps,
            feed_rate=g.feed_deg_per_min,
            settings=g.settings,
            homing=g.homing,
        )
    from rig.gimbals.sketch import SketchGimbal

    return SketchGimbal(g.port, site.limits, site.steps, baud=g.baud)


def _real_camera(site: Site, clock: WallClock) -> Camera:
    c = site.camera
    exposure = c.exposure or None
    if c.backend == "opencv":
        from rig.cameras.opencv import OpenCVCamera

        return OpenCVCamera(c.source, width=c.width, height=c.height, exposure=exposure, clock=clock)
    from rig.cameras.spinnaker import SpinnakerCamera

    serial = str(c.source) if c.source not in (0, "", "0") else None
    return SpinnakerCamera(serial, width=c.width, height=c.height, exposure_us=exposure, clock=clock)


def sim_world(site: Site, roster: Roster) -> World:
    """The simulated bench for a site: the roster's plants, each a little off
    its stored position, among clutter; the same world every night (its seed)."""
    sim = site.sim
    config = WorldConfig(
        focal_px=sim.focal_px,
        rig_height_m=sim.rig_height_m,
        cluttered=sim.cluttered,
        reference_width=site.camera.width,
        kind=sim.world,
        plant_sources=sim.plant_sources,
    )
    return World.for_roster([(p.id, p.pan, p.tilt) for p in roster.plants], seed=sim.seed, config=config)


def _simulated(site: Site, roster: Roster, day: int) -> BuiltRig:
    width, height = site.camera.width, site.camera.height
    clock = SimClock()
    lamp = SimLamp()
    gimbal = SimGimbal(clock, site.limits, site.steps, lamp=lamp)
    zoom = SimZoom()
    # The simulated bench is dark at night only where selfcam switches its lamp.
    seen_lamp = lamp if site.lights.switch == "gimbal" else None
    camera = SimCamera(
        sim_world(site, roster),
        gimbal,
        zoom,
        clock,
        width,
        height,
        day=day,
        seed=site.sim.seed * 1000 + day,
        lamp=seen_lamp,
    )
    return BuiltRig(Rig(camera, gimbal, zoom, clock), site_calibration(site), simulated=True)


def sim_start_time(site: Site, night: dt.date) -> dt.datetime:
    """When a simulated night starts: the site's start time on that date."""
    return dt.datetime.combine(night, dt.time.fromisoformat(site.sim.start), tzinfo=site.timezone)
