"""Building the rig a site config describes: its camera, gimbal and zoom, the
clock they share, and the calibration that turns pixel offsets into degrees."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from rig.calibration import Calibration
from rig.camera import Camera
from rig.clock import SimClock, WallClock
from rig.gimbal import Gimbal
from rig.problems import bad_input
from rig.rig import Rig
from rig.sim.devices import SimCamera, SimGimbal, SimZoom
from rig.sim.world import World, WorldConfig
from rig.zoom import DigitalZoom
from scheduler.roster import Roster
from scheduler.site import Site


@dataclass
class BuiltRig:
    rig: Rig
    calibration: Calibration | None  # None only when asked for a rig without one (to calibrate it)
    simulated: bool


def build_rig(site: Site, roster: Roster, day: int, require_calibration: bool = True) -> BuiltRig:
    """The site's rig, connected. A real rig needs its calibration (from
    `selfcam calibrate --site`) unless ``require_calibration`` is False."""
    if site.is_simulated:
        built = _simulated(site, roster, day)
    else:
        built = _real(site, require_calibration)
    if built.calibration is not None:
        built.calibration.check_resolution(*built.rig.camera.resolution)
    return built


def _real(site: Site, require_calibration: bool) -> BuiltRig:
    path = site.calibration_path
    if path is None and require_calibration:
        raise bad_input(site.path, "a real rig needs its calibration: run `selfcam calibrate --site "
                        f"{site.path}` and set calibration = \"<file>.json\"", item="site", key="calibration")
    calibration = Calibration.load(path) if path else None
    clock = WallClock()
    gimbal = _real_gimbal(site)
    try:
        camera = _real_camera(site, clock)
    except BaseException:
        gimbal.close()
        raise
    return BuiltRig(Rig(camera, gimbal, DigitalZoom(), clock), calibration, simulated=False)


def _real_gimbal(site: Site) -> Gimbal:
    g = site["gimbal"]
    if g["backend"] == "grbl":
        from rig.grbl import GrblGimbal
        return GrblGimbal(g["port"], baud=g["baud"], limits=site.limits, steps=site.steps,
                          feed_rate=float(g["feed_deg_per_min"]), homing=bool(g["homing"]))
    from rig.sketch_gimbal import SketchGimbal
    return SketchGimbal(g["port"], site.limits, site.steps, baud=g["baud"])


def _real_camera(site: Site, clock: WallClock) -> Camera:
    c = site["camera"]
    exposure = float(c["exposure"]) or None
    if c["backend"] == "opencv":
        from rig.opencv_camera import OpenCVCamera
        return OpenCVCamera(c["source"], width=c["width"], height=c["height"], exposure=exposure, clock=clock)
    from rig.spinnaker_camera import SpinnakerCamera
    serial = str(c["source"]) if c["source"] not in (0, "", "0") else None
    return SpinnakerCamera(serial, width=c["width"], height=c["height"], exposure_us=exposure, clock=clock)


def sim_world(site: Site, roster: Roster) -> World:
    """The simulated bench for a site: the roster's plants, each a little off
    its stored position, among clutter; the same world every night (its seed)."""
    sim = site["sim"]
    config = WorldConfig(focal_px=float(sim["focal_px"]), rig_height_m=float(sim["rig_height_m"]),
                         cluttered=bool(sim["cluttered"]), reference_width=int(site["camera"]["width"]),
                         # plant_sources is set only by benchmarks (test-only plants), never by a site file
                         kind=sim["world"], plant_sources=sim.get("plant_sources", "train"))
    return World.for_roster([(p.id, p.pan, p.tilt) for p in roster.plants], seed=int(sim["seed"]), config=config)


def _simulated(site: Site, roster: Roster, day: int) -> BuiltRig:
    camera_cfg = site["camera"]
    width, height = int(camera_cfg["width"]), int(camera_cfg["height"])
    clock = SimClock()
    gimbal = SimGimbal(clock, site.limits, site.steps)
    zoom = SimZoom()
    camera = SimCamera(sim_world(site, roster), gimbal, zoom, clock, width, height, day=day,
                       seed=int(site["sim"]["seed"]) * 1000 + day)
    calibration = (Calibration.load(site.calibration_path) if site.calibration_path else
                   Calibration.ideal(width, height, float(site["sim"]["focal_px"]), rig_id=site.rig_id))
    return BuiltRig(Rig(camera, gimbal, zoom, clock), calibration, simulated=True)


def sim_start_time(site: Site, night: dt.date) -> dt.datetime:
    """When a simulated night starts: the site's start time on that date."""
    return dt.datetime.combine(night, dt.time.fromisoformat(site["sim"]["start"]), tzinfo=site.timezone)
