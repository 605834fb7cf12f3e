"""What a saved image holds: by default the camera's own pixels of the zoom
window (the digital zoom's crop, never upsampled), or, when the site asks, the
policy's view scaled back to the sensor's size; the growth series measures
both in the same level-0 pixels."""

from __future__ import annotations

import numpy as np
import pytest

from rig.clock import SimClock
from rig.rig import Rig
from rig.sim.devices import SimGimbal
from rig.zoom import DigitalZoom, window_fraction
from scheduler.growth import projected_area


class StillCamera:
    """A fixed 320×180 frame: a green disc of radius 20 on grey."""

    resolution = (320, 180)

    def __init__(self):
        yy, xx = np.mgrid[:180, :320]
        self.image = np.full((180, 320, 3), 128, np.uint8)
        self.image[(xx - 160) ** 2 + (yy - 90) ** 2 <= 20**2] = (40, 170, 60)

    def grab(self, not_before=None):
        return self.image.copy()

    def close(self):
        pass


def test_the_crop_is_the_sensors_pixels_and_the_view_its_upsampled_copy():
    clock = SimClock()
    rig = Rig(StillCamera(), SimGimbal(clock), DigitalZoom(), clock)
    rig.move_to(0.0, 0.0, 8)
    view = rig.frame()
    native = rig.last_view_pixels()
    assert view.shape == (180, 320, 3)
    assert native.shape == (round(180 * window_fraction(8)), round(320 * window_fraction(8)), 3)
    assert np.array_equal(native, StillCamera().image[36:144, 64:256]), "no resampling: the sensor's own pixels"


@pytest.mark.parametrize("level", [0, 4, 8])
def test_growth_areas_agree_between_the_crop_and_the_upsampled_view(level):
    clock = SimClock()
    rig = Rig(StillCamera(), SimGimbal(clock), DigitalZoom(), clock)
    rig.move_to(0.0, 0.0, level)
    view = rig.frame()
    _, from_view = projected_area(view, level)
    _, from_crop = projected_area(rig.last_view_pixels(), level, sensor_width=320)
    assert from_crop == pytest.approx(np.pi * 20**2, rel=0.03)
    assert from_view == pytest.approx(from_crop, rel=0.03)


@pytest.mark.parametrize("upsampled", [False, True])
def test_a_real_rig_night_saves_what_the_site_asks_for(real_site, upsampled):
    import csv
    import json

    import cv2

    from scheduler.cli import main

    site_path, _ = real_site
    if upsampled:
        site_path.write_text(site_path.read_text().replace("height = 180", "height = 180\nsave_upsampled = true"))
    assert main(["night", "--site", str(site_path), "--date", "2026-12-08", "--quiet"]) in (0, 1)
    captures = site_path.parent / "captures"
    rows = [row for row in csv.DictReader(open(captures / "manifest.csv")) if row["image"]]
    assert rows
    for row in rows:
        image = cv2.imread(str(captures / row["image"]))
        sidecar = json.loads((captures / row["sidecar"]).read_text())
        keep = window_fraction(int(row["zoom"]))
        expected = (180, 320) if upsampled else (round(180 * keep), round(320 * keep))
        assert image.shape[:2] == expected
        assert sidecar["saved_pixels"] == ("upsampled" if upsampled else "native-crop")
        assert sidecar["sensor_size"] == [320, 180]
