"""The simulated world's geometry: projections follow K·R, panning by the angle
of a pixel offset recentres a point, the gimbal quantises and enforces limits."""

from __future__ import annotations

import numpy as np
import pytest

from rig.calibration import geometry
from rig.calibration.model import Calibration
from rig.clock import SimClock
from rig.gimbals.base import GimbalLimits, LimitError, StepSize
from rig.sim.devices import AxisMotion, SimGimbal
from rig.sim.world import View, World, WorldConfig


@pytest.fixture(scope="module")
def world() -> World:
    return World.for_roster([("P1", 0.0, -35.0), ("P2", 10.0, -30.0)], seed=3, config=WorldConfig(clutter=5))


def test_world_point_projects_where_K_R_says(world):
    view = View(pan=7.0, tilt=-33.0, zoom=3, width=1280, height=720)
    K = world.camera_matrix(view)
    point = np.array([0.3, 1.1, 0.0])
    R_cw = geometry.camera_to_world(view.pan, view.tilt).T
    expected = K @ (R_cw @ (point - world.centre))
    u, v = geometry.project(K, view.pan, view.tilt, world.centre, point[None])[0]
    assert (u, v) == pytest.approx(tuple(expected[:2] / expected[2]), abs=1e-9)
    # The optical axis meets the image centre.
    axis = geometry.camera_to_world(view.pan, view.tilt)[:, 2]
    assert tuple(
        geometry.project(K, view.pan, view.tilt, world.centre, (world.centre + axis)[None])[0]
    ) == pytest.approx((640.0, 360.0))


def test_zoom_level_scales_the_focal_length(world):
    f0 = world.camera_matrix(View(0, -30, 0))[0, 0]
    assert f0 == pytest.approx(4800.0)
    assert world.camera_matrix(View(0, -30, 10))[0, 0] == pytest.approx(4800.0 / 0.5)


@pytest.mark.parametrize("tilt", [0.0, -35.0])
@pytest.mark.parametrize("pixel", [(960, 540), (40, 540), (1880, 540), (960, 30), (40, 30), (1880, 1050)])
def test_panning_by_the_offset_angle_recentres_within_one_step(world, tilt, pixel):
    """A world point seen at any pixel is brought to the centre, after the
    ray conversion and quantisation to motor steps, within one step."""
    steps = StepSize()
    view = View(pan=3.0, tilt=tilt)
    K = world.camera_matrix(view)
    target_world = world.centre + geometry.camera_to_world(view.pan, view.tilt) @ geometry.pixel_ray(K, *pixel)
    dx = (pixel[0] - 960) / 960
    dy = -(pixel[1] - 540) / 540
    calibration = Calibration.ideal(1920, 1080, 4800.0)
    pan, tilt_new = calibration.offset_to_target(
        dx, dy, width=1920, height=1080, zoom_level=0, pan=view.pan, tilt=view.tilt
    )
    pan, tilt_new = steps.quantise(pan, tilt_new)
    u, v = geometry.project(K, pan, tilt_new, world.centre, target_world[None])[0]
    # One step is 0.107° of pan and 0.057° of tilt: that many pixels at f = 4800.
    step_px = np.tan(np.radians([steps.pan, steps.tilt])) * 4800
    assert abs(u - 960) <= step_px[0] and abs(v - 540) <= step_px[1]


def test_truth_of_a_centred_subject_is_zero(world):
    pan, tilt = world.centring_pose("P2", day=5)
    truth = world.truth(View(pan, tilt, 0), 5, "P2")
    assert abs(truth.dx) < 1e-5 and abs(truth.dy) < 1e-5
    assert truth.in_view


def test_truth_bounds_the_rendered_saliency_mask(world):
    view = View(*world.centring_pose("P1", day=10), zoom=6, width=640, height=360)
    truth = world.truth(view, 10, "P1")
    ys, xs = np.nonzero(world.saliency_mask(view, 10, ["P1"]))
    x0, y0, x1, y1 = truth.bbox_px
    assert xs.min() >= x0 - 1.5 and xs.max() <= x1 + 1.5 and ys.min() >= y0 - 1.5 and ys.max() <= y1 + 1.5
    # ...and tightly: within 2 % of the frame of the rendered extent on each side.
    assert abs(xs.min() - x0) < 13 and abs(xs.max() + 1 - x1) < 13


def test_plants_grow_day_by_day(world):
    view = View(*world.centring_pose("P1", 0), zoom=0, width=640, height=360)
    areas = [np.count_nonzero(world.saliency_mask(view, day, ["P1"])) for day in (0, 7, 14)]
    assert areas[0] < areas[1] < areas[2]


def test_pots_sit_a_little_away_from_the_roster_position(world):
    truth = world.truth(View(0.0, -35.0, 0), 0, "P1")
    assert 0.0 < np.hypot(truth.dx, truth.dy) < 0.6


def test_rendering_is_deterministic_from_the_seed():
    a = World.for_roster([("P1", 0.0, -35.0)], seed=11, config=WorldConfig(clutter=5))
    b = World.for_roster([("P1", 0.0, -35.0)], seed=11, config=WorldConfig(clutter=5))
    view = View(0.0, -35.0, 2, 320, 180)
    np.testing.assert_array_equal(
        a.render(view, 3, np.random.default_rng(1)), b.render(view, 3, np.random.default_rng(1))
    )


def test_gimbal_quantises_to_steps_and_enforces_limits():
    clock = SimClock()
    gimbal = SimGimbal(clock, GimbalLimits(-30, 30, -60, 10), StepSize(0.107, 0.057))
    pan, tilt = gimbal.move_to(10.0, -20.0)
    assert pan == pytest.approx(round(10.0 / 0.107) * 0.107)
    assert tilt == pytest.approx(round(-20.0 / 0.057) * 0.057)
    with pytest.raises(LimitError, match="outside the soft limits"):
        gimbal.move_to(31.0, 0.0)
    assert gimbal.position() == (pan, tilt)  # a refused move moves nothing


def test_a_move_takes_the_time_of_its_trapezoid():
    clock = SimClock()
    motion = AxisMotion(max_speed=40.0, acceleration=80.0)
    gimbal = SimGimbal(clock, pan=motion, tilt=motion)
    gimbal.move_to(40.0, 0.0)  # 20° accelerating+braking, 20° cruising at 40°/s
    assert clock.now() == pytest.approx(40 / 40 + 40 / 80, rel=1e-3)
    start = clock.now()
    gimbal.move_to(40.0 + 0.107 * 10, 0.0)  # a short move is a triangle
    assert clock.now() - start == pytest.approx(2 * np.sqrt(1.07 / 80), rel=0.02)
