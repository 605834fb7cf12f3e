"""Building the rig a site config describes: its camera, gimbal and zoom, the
clock they share, and the calibration that turns pixel offsets into degrees."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from rig.calibration import Calibration
from rig.clock import SimClock
from rig.rig import Rig
from rig.sim.devices import SimCamera, SimGimbal, SimZoom
from rig.sim.world import World, WorldConfig
from scheduler.roster import Roster
from scheduler.site import Site


@dataclass
class BuiltRig:
    rig: Rig
    calibration: Calibration
    simulated: bool


def build_rig(site: Site, roster: Roster, day: int) -> BuiltRig:
    if site.is_simulated:
        return _simulated(site, roster, day)
    raise NotImplementedError(f"{site.path}: real rig backends are configured in [gimbal] and [camera]")


def sim_world(site: Site, roster: Roster) -> World:
    """The simulated bench for a site: the roster's plants, each a little off
    its stored position, among clutter; the same world every night (its seed)."""
    sim = site["sim"]
    config = WorldConfig(focal_px=float(sim["focal_px"]), rig_height_m=float(sim["rig_height_m"]),
                         cluttered=bool(sim["cluttered"]), reference_width=int(site["camera"]["width"]))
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
