"""The growth notebook, run with nbclient on a real kernel: on a 14-night
simulated series made by the night code, and on the real Arabidopsis series
in ../shared/data; and the area measurement it relies on (scheduler/growth.py)."""

from __future__ import annotations

import datetime as dt
import json
import sys
from pathlib import Path

import cv2
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from scheduler.captures import CaptureStore, row_from_sidecar
from scheduler.growth import load_series, plant_mask, projected_area, rank_correlation
from tests.conftest import REPO
from tests.night_sites import imaged_nights, real_series

NOTEBOOK = REPO / "notebooks" / "growth_series.ipynb"
KERNEL = "selfcam-test"


@pytest.fixture(scope="module")
def kernel(tmp_path_factory) -> str:
    """A kernel spec for this very interpreter (the venv's), found through
    JUPYTER_PATH: nothing needs installing, and no other Python is picked up."""
    folder = tmp_path_factory.mktemp("jupyter")
    spec = folder / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(
        json.dumps(
            {
                "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": "selfcam tests",
                "language": "python",
            }
        )
    )
    patch = pytest.MonkeyPatch()
    patch.setenv("JUPYTER_PATH", str(folder))
    yield KERNEL
    patch.undo()


def run_notebook(
    captures: Path, kernel: str, workdir: Path, monkeypatch, site: Path | None = None
) -> nbformat.NotebookNode:
    monkeypatch.setenv("SELFCAM_CAPTURES", str(captures))
    if site is not None:
        monkeypatch.setenv("SELFCAM_SITE", str(site))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(notebook, timeout=600, kernel_name=kernel, resources={"metadata": {"path": str(workdir)}}).execute()
    return notebook


def outputs(notebook: nbformat.NotebookNode, mime: str) -> list:
    return [
        o["data"][mime]
        for cell in notebook.cells
        if cell.cell_type == "code"
        for o in cell.get("outputs", [])
        if mime in o.get("data", {})
    ]


@pytest.fixture(scope="module")
def sim_series(tmp_path_factory) -> Path:
    """14 nights of the 3-plant test bench, imaged by the night code (320×180)."""
    return imaged_nights(tmp_path_factory.mktemp("series"), range(14))


def test_the_notebook_shows_and_measures_a_14_night_simulated_series(sim_series, kernel, tmp_path, monkeypatch):
    notebook = run_notebook(sim_series, kernel, tmp_path, monkeypatch, site=sim_series.parent / "site.toml")
    # the grid, the grid with outlines, the growth curves, mm², the time-lapse strip; and the GIF
    assert len(outputs(notebook, "image/png")) == 5 and len(outputs(notebook, "image/gif")) == 1
    printed = "".join(
        outputs(notebook, "text/plain") + [o.get("text", "") for c in notebook.cells for o in c.get("outputs", [])]
    )
    assert "42 images of 3 plants over 14 nights" in printed
    assert "42 images measured" in printed
    summary = outputs(notebook, "application/json")[0]
    assert sorted(summary) == ["A1", "A2", "B3"]
    for plant, data in summary.items():
        areas = data["area_px0"]
        assert len(areas) == 14
        assert data["rank_correlation"] >= 0.9, (plant, areas)
        assert areas[-1] > 3 * max(areas[0], 1.0), (plant, areas)


def test_on_the_real_arabidopsis_series_the_area_rises_over_the_12_days(kernel, tmp_path, monkeypatch):
    captures = real_series(tmp_path / "captures")
    notebook = run_notebook(captures, kernel, tmp_path, monkeypatch)
    data = outputs(notebook, "application/json")[0]["arabidopsis-17"]
    assert data["nights"][0] == "2019-10-22" and len(data["nights"]) == 12
    assert data["rank_correlation"] >= 0.95, data["area_px0"]
    assert data["growth"] > 10  # a seedling's four leaves to a rosette: about 40× here


# -- the measurement ------------------------------------------------------------------------------


def soil_with(plant_radius: int, rim: bool, size: tuple[int, int] = (240, 320)) -> np.ndarray:
    image = np.zeros((*size, 3), np.uint8)
    image[:] = (40, 60, 90)  # brown soil (BGR)
    centre = (size[1] // 2, size[0] // 2)
    if rim:
        cv2.circle(image, centre, 110, (60, 150, 70), 14)  # a green pot rim, well away from the plant
    cv2.circle(image, centre, plant_radius, (40, 170, 60), -1)  # a leafy disc
    return image


@pytest.mark.parametrize("rim", [False, True])
def test_the_plant_area_is_the_green_disc_and_not_a_green_pot_rim(rim):
    image = soil_with(40, rim)
    pixels, at_zoom0 = projected_area(image, zoom=10)
    assert pixels == pytest.approx(np.pi * 40**2, rel=0.03)
    assert at_zoom0 == pytest.approx(pixels * 0.25)  # level 10 shows half the width and height


def test_a_green_rim_the_leaves_have_grown_onto_is_cut_away_even_with_noise_holes_in_it():
    """A rosette whose leaves reach the pot's green rim, the rim speckled by
    the sensor's noise with pixel-sized holes: only the leaves are plant, not
    the half of the rim that a hull round those holes would take in."""
    image = np.zeros((360, 640, 3), np.uint8)
    image[:] = (30, 60, 25)  # a dark green bench, too dark to pass for leaves
    cv2.ellipse(image, (320, 180), (230, 110), 0, 0, 360, (90, 190, 100), -1)  # the light green rim ...
    cv2.ellipse(image, (320, 180), (200, 90), 0, 0, 360, (40, 60, 90), -1)  # ... round the brown soil
    leaves = np.zeros(image.shape[:2], np.uint8)
    for angle in (0, 72, 144, 216, 288):  # five leaves, the first reaching the rim
        tip = (int(320 + 205 * np.cos(np.radians(angle))), int(180 + 70 * np.sin(np.radians(angle))))
        cv2.line(leaves, (320, 180), tip, 255, 36)
    image[leaves > 0] = (40, 170, 60)
    rng = np.random.default_rng(3)
    rim_band = np.zeros_like(leaves)
    cv2.ellipse(rim_band, (320, 180), (215, 100), 0, 0, 360, 255, 12)
    specks = (rim_band > 0) & (leaves == 0) & (rng.random(leaves.shape) < 0.01)
    image[specks] = (40, 60, 90)  # noise: rim pixels that fail the vegetation test
    mask = plant_mask(image) > 0
    leaf_pixels = np.count_nonzero(leaves)
    assert np.count_nonzero(mask) == pytest.approx(leaf_pixels, rel=0.06)
    assert np.count_nonzero(mask & (leaves == 0)) < 0.05 * leaf_pixels


def test_a_frame_without_vegetation_has_no_plant():
    grey = np.full((120, 160, 3), 128, np.uint8)
    assert np.count_nonzero(plant_mask(grey)) == 0


def test_the_series_keeps_the_last_image_of_a_night_and_skips_failures(tmp_path):
    store = CaptureStore(tmp_path)
    for minute, status in ((0, "converged"), (5, "converged"), (9, "failed")):
        taken = dt.datetime(2026, 12, 8, 22, minute, tzinfo=dt.UTC)
        paths = store.paths(taken.date(), "A1", taken)
        sidecar = {"plant_id": "A1", "night": "2026-12-08", "time": taken.isoformat(), "status": status, "zoom": 4}
        image = store.relative(paths.image) if status != "failed" else ""
        if image:
            store.save(paths, soil_with(20, False), sidecar)
        store.append({**row_from_sidecar(sidecar, image, store.relative(paths.sidecar) if image else "")})
    series = load_series(tmp_path)
    assert len(series) == 1 and series[0].time.minute == 5 and series[0].zoom == 4


def test_rank_correlation():
    assert rank_correlation([1, 2, 3, 4]) == 1.0
    assert rank_correlation([4, 3, 2, 1]) == -1.0
    assert rank_correlation([5]) is None
