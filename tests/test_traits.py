"""`selfcam traits`: the plant's area in mm² from the rig's geometry, checked
against the simulator's truth on a series imaged by the night code; the
neighbour left out; bad input flagged or refused."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import cv2
import numpy as np
import pandas
import pytest

from rig.calibration.model import Calibration
from scheduler.cli import main
from scheduler.growth import segment
from scheduler.site import load_site
from scheduler.traits import COLUMNS, BenchGeometry
from tests.conftest import REAL_SITE, SITE_TEMPLATE
from tests.night_sites import imaged_nights

NIGHTS = (0, 6, 12)


@pytest.fixture(scope="module")
def series(tmp_path_factory) -> Path:
    """Three nights, days 0, 6 and 12, of the 3-plant test bench at 640×360; the site's path."""
    return imaged_nights(tmp_path_factory.mktemp("traits"), NIGHTS, SITE_TEMPLATE).parent / "site.toml"


def traits_of(site: Path, out: Path, *extra: str) -> pandas.DataFrame:
    assert main(["traits", "--site", str(site), "--out", str(out), *extra]) == 0
    return pandas.read_csv(out, parse_dates=["night"], keep_default_na=False, na_values=[""])


def test_traits_in_mm2_match_the_simulators_truth_and_load_in_one_line(series, tmp_path, capsys):
    table = traits_of(series, tmp_path / "traits.csv")
    assert tuple(table.columns) == COLUMNS
    assert len(table) == 3 * len(NIGHTS)
    assert str(table["night"].dtype).startswith("datetime64")
    assert table["truth_area_mm2"].notna().all()
    trusted = table[table["quality"].isna()]
    assert len(trusted) >= len(table) // 2, table[["plant_id", "night", "quality"]]
    error = (trusted["area_mm2"] - trusted["truth_area_mm2"]).abs() / trusted["truth_area_mm2"]
    assert statistics.median(error) <= 0.05 and error.max() <= 0.15, trusted[["image", "area_mm2", "truth_area_mm2"]]
    assert "against the simulator's truth" in capsys.readouterr().out


def test_the_measured_area_grows_where_the_true_area_does(series, tmp_path):
    table = traits_of(series, tmp_path / "traits.csv", "--jobs", "1")
    for plant, own in table[table["quality"].isna()].groupby("plant_id"):
        own = own.sort_values("night")
        for (_, earlier), (_, later) in zip(own.iloc[:-1].iterrows(), own.iloc[1:].iterrows()):
            if later["truth_area_mm2"] > 1.2 * earlier["truth_area_mm2"]:
                assert later["area_mm2"] > earlier["area_mm2"], (plant, earlier["night"], later["night"])


def test_a_missing_image_and_a_sidecar_without_zoom_are_flagged_rows(series, tmp_path):
    captures = load_site(series).output
    images = sorted(captures.glob("*/*.png"))
    moved = tmp_path / "moved.png"
    images[0].rename(moved)
    sidecar = images[1].with_suffix(".json")
    original = sidecar.read_text()
    data = json.loads(original)
    del data["zoom"]
    sidecar.write_text(json.dumps(data))
    try:
        table = traits_of(series, tmp_path / "traits.csv").set_index("image")
    finally:
        moved.rename(images[0])
        sidecar.write_text(original)
    first, second = (table.loc[str(p.relative_to(captures))] for p in images[:2])
    assert first["quality"] == "image missing or unreadable" and math.isnan(first["area_mm2"])
    assert "sidecar lacks zoom" in second["quality"] and math.isnan(second["area_mm2"]) and second["area_px"] > 0


def test_a_real_site_without_geometry_is_refused_with_the_key_to_set(tmp_path, capsys):
    (tmp_path / "cal.json").write_text(json.dumps(Calibration.ideal(320, 180, 400.0).to_json()))
    (tmp_path / "site.toml").write_text(REAL_SITE.format(calibration="cal.json", port="/dev/null", video="v.avi"))
    (tmp_path / "roster.toml").write_text("")
    (tmp_path / "captures").mkdir()
    (tmp_path / "captures" / "manifest.csv").write_text("night,plant_id,status,image,sidecar\n")
    assert main(["traits", "--site", str(tmp_path / "site.toml")]) == 2
    error = capsys.readouterr().err
    assert "[geometry]" in error and "camera_height_m" in error and "site.toml" in error


def test_a_folder_without_manifest_is_refused(series, tmp_path, capsys):
    assert main(["traits", "--site", str(series), "--captures", str(tmp_path)]) == 2
    assert "manifest.csv" in capsys.readouterr().err


def disc(image: np.ndarray, centre: tuple[int, int], radius: int) -> None:
    cv2.circle(image, centre, radius, (40, 170, 60), -1)


def test_a_neighbour_in_view_is_counted_and_never_measured():
    image = np.full((360, 640, 3), (40, 60, 90), np.uint8)  # brown soil
    disc(image, (320, 180), 50)
    alone = np.count_nonzero(segment(image).plant)
    disc(image, (560, 90), 45)  # the next pot's plant, well apart
    seen = segment(image)
    assert np.count_nonzero(seen.plant) == alone
    assert seen.neighbours == 1 and not seen.merged_far


def test_looking_straight_down_every_pixel_covers_height_over_focal_squared():
    geometry = BenchGeometry(Calibration.ideal(640, 360, 500.0), camera_height_m=1.0)
    K = geometry.image_matrix((640, 360), (640, 360), zoom=0)
    areas = geometry.pixel_areas_mm2(K, 0.0, -90.0, np.array([320.0, 0.0]), np.array([180.0, 0.0]))
    assert areas is not None
    assert areas[0] == pytest.approx((1000.0 / 500.0) ** 2)
    assert areas[1] == pytest.approx(areas[0])  # a plane parallel to the sensor: every pixel covers the same


@pytest.mark.parametrize("zoom", [0, 8])
def test_an_oblique_pixels_area_is_the_footprint_its_neighbours_bound(zoom):
    geometry = BenchGeometry(Calibration.ideal(640, 360, 500.0), camera_height_m=0.7)
    K = geometry.image_matrix((640, 360), (640 - 32 * zoom, 360 - 18 * zoom), zoom)  # a native crop
    u, v = np.array([100.0, 101.0, 100.0]), np.array([200.0, 200.0, 201.0])
    corner, right, below = geometry.plane_points_mm(K, 20.0, -35.0, u, v)
    (ax, ay), (bx, by) = right - corner, below - corner
    footprint = abs(ax * by - ay * bx)
    assert geometry.pixel_areas_mm2(K, 20.0, -35.0, u[:1], v[:1])[0] == pytest.approx(footprint, rel=0.01)


def test_a_view_above_the_horizon_has_no_mm2():
    geometry = BenchGeometry(Calibration.ideal(640, 360, 500.0), camera_height_m=0.7)
    K = geometry.image_matrix((640, 360), (640, 360), 0)
    assert geometry.pixel_areas_mm2(K, 0.0, 10.0, np.array([320.0]), np.array([100.0])) is None
