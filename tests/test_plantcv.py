"""PlantCV's own analysis of the captures (configs/plantcv_workflow.py, run by
the real ``plantcv-run-workflow``), read back by scheduler/plantcv_results.py
and compared with selfcam's area (scheduler/growth.py) on a simulated series
and on the real Arabidopsis series in ../shared/data; and the reader's checks.

PlantCV lives in a venv of its own (docs/plantcv.md): the tests find
``plantcv-run-workflow`` in $SELFCAM_PLANTCV_BIN, else in .venv-plantcv/bin
(``make install-plantcv``), else on PATH."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from scheduler.captures import read_manifest
from scheduler.cli import main
from scheduler.growth import projected_area, rank_correlation
from scheduler.plantcv_results import join_plantcv, read_plantcv_areas
from tests.conftest import REPO
from tests.night_sites import imaged_nights, real_series
from validation.problems import BadInput

RUN_WORKFLOW = "plantcv-run-workflow"
MISSING = "PlantCV is an optional extra in a venv of its own: make install-plantcv (or set SELFCAM_PLANTCV_BIN)"

# |PlantCV − selfcam| / selfcam, measured on 2026-12-17 (docs/plantcv.md) and held here with a margin.
SIM_MEDIAN, SIM_MOST = 0.10, 0.20  # 4 nights of the bench, trusted images: median 0.02, 7 of 8 within 0.2
REAL_MEDIAN, REAL_WORST = 0.30, 0.50  # the Danforth series: median 0.08, worst 0.41


@pytest.fixture(scope="module")
def plantcv_bin() -> Path:
    """The folder of the plantcv-run-workflow to use, whose ``python`` has PlantCV."""
    given = os.environ.get("SELFCAM_PLANTCV_BIN")
    candidates = [Path(given)] if given else [REPO / ".venv-plantcv" / "bin"]
    found = shutil.which(RUN_WORKFLOW)
    candidates += [Path(found).parent] if found else []
    for folder in candidates:
        if (folder / RUN_WORKFLOW).is_file() and _has_plantcv(folder):
            return folder
    pytest.skip(MISSING)


def _has_plantcv(folder: Path) -> bool:
    python = folder / "python"
    return python.is_file() and subprocess.run([python, "-c", "import plantcv"], capture_output=True).returncode == 0


def run_plantcv(plantcv_bin: Path, captures: Path) -> Path:
    """configs/plantcv.json as shipped (two workers), run beside ``captures``
    (its input_dir); returns the results JSON."""
    config = json.loads((REPO / "configs" / "plantcv.json").read_text())
    config["workflow"] = str(REPO / "configs" / "plantcv_workflow.py")
    config["cluster_config"]["n_workers"] = 2  # each image's job spends about 7 s importing PlantCV
    workdir = captures.parent
    (workdir / "plantcv.json").write_text(json.dumps(config))
    # the workflow runs as `python ...`: PATH must find the venv's python first
    env = {**os.environ, "PATH": f"{plantcv_bin}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(
        [plantcv_bin / RUN_WORKFLOW, "--config", "plantcv.json"],
        cwd=workdir,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return workdir / config["json"]


def agreement(captures: Path, areas: dict[str, int]) -> dict[str, tuple[int, int]]:
    """{image: (PlantCV's area, selfcam's)} for every image in the manifest."""
    images = [row["image"] for row in read_manifest(captures / "manifest.csv") if row["image"]]
    assert sorted(areas) == sorted(images)
    return {image: (areas[image], projected_area(cv2.imread(str(captures / image)))[0]) for image in images}


def relative_differences(pairs: dict[str, tuple[int, int]]) -> np.ndarray:
    return np.array([abs(theirs - ours) / ours for theirs, ours in pairs.values() if ours > 0])


@pytest.mark.slow
def test_plantcv_measures_a_simulated_series_as_selfcam_does(plantcv_bin, tmp_path):
    captures = imaged_nights(tmp_path, range(0, 12, 3))
    results_json = run_plantcv(plantcv_bin, captures)
    pairs = agreement(captures, read_plantcv_areas(results_json, captures))
    assert len(pairs) == 12
    site, table = captures.parent / "site.toml", tmp_path / "traits.csv"
    assert main(["traits", "--site", str(site), "--plantcv", str(results_json), "--out", str(table)]) == 0
    with table.open() as handle:
        joined = {row["image"]: row for row in csv.DictReader(handle)}
    assert all(int(joined[image]["plantcv_area_px"]) == theirs for image, (theirs, _) in pairs.items())
    assert any(row["plantcv_area_mm2"] for row in joined.values())
    # where selfcam trusts its own number (a plant cut by the frame or merged with a neighbour is flagged)
    trusted = {image: pair for image, pair in pairs.items() if not joined[image]["quality"]}
    differences = relative_differences(trusted)
    assert len(differences) >= 6, joined
    assert np.median(differences) <= SIM_MEDIAN, trusted
    assert np.mean(differences <= SIM_MOST) >= 0.8, trusted  # a green pot rim by the leaves: PlantCV counts it
    for image, (theirs, ours) in pairs.items():
        if ours == 0:  # the rig did not centre a plant: neither finds one
            assert theirs < 50, (image, theirs)


@pytest.mark.slow
def test_plantcv_measures_the_real_arabidopsis_series_as_selfcam_does(plantcv_bin, tmp_path):
    captures = real_series(tmp_path / "captures")
    pairs = agreement(captures, read_plantcv_areas(run_plantcv(plantcv_bin, captures), captures))
    assert len(pairs) == 12
    differences = relative_differences(pairs)
    assert np.median(differences) <= REAL_MEDIAN and differences.max() <= REAL_WORST, pairs
    days = [theirs for _, (theirs, _) in sorted(pairs.items())]
    assert rank_correlation(days) >= 0.95 and days[-1] > 10 * days[0], days


# -- reading PlantCV's results -------------------------------------------------------------------


def entity(image: str, area: object = 1058.0) -> dict:
    """One entry as plantcv-run-workflow writes it (trimmed to what is read)."""
    observations = {"default_1": {"area": {"trait": "area", "scale": "pixels", "value": area}}}
    return {"metadata": {"image": {"value": [image]}}, "observations": observations if area is not None else {}}


def results(folder: Path, entities: list) -> Path:
    path = folder / "plantcv-results.json"
    path.write_text(json.dumps({"variables": {}, "entities": entities}))
    return path


def problems(error: pytest.ExceptionInfo[BadInput]) -> list[str]:
    return [str(p) for p in error.value.problems]


def test_areas_are_keyed_by_the_manifest_image_path(tmp_path):
    absolute = str(tmp_path / "captures" / "2026-12-02" / "A2_2026-12-02-22-00-02.png")
    path = results(tmp_path, [entity("captures/2026-12-01/A1_2026-12-01-22-00-05.png"), entity(absolute, 7)])
    assert read_plantcv_areas(path, tmp_path / "captures") == {
        "2026-12-01/A1_2026-12-01-22-00-05.png": 1058,
        "2026-12-02/A2_2026-12-02-22-00-02.png": 7,
    }


def test_a_missing_or_foreign_file_is_bad_input(tmp_path):
    with pytest.raises(BadInput, match="missing.json: no such file"):
        read_plantcv_areas(tmp_path / "missing.json", tmp_path)
    (tmp_path / "cut.json").write_text('{"entities": [')
    with pytest.raises(BadInput, match="cut.json: cannot be read as JSON"):
        read_plantcv_areas(tmp_path / "cut.json", tmp_path)
    (tmp_path / "other.json").write_text('[{"area": 3}]')
    with pytest.raises(BadInput, match="other.json: not PlantCV results"):
        read_plantcv_areas(tmp_path / "other.json", tmp_path)


def test_every_bad_entry_is_named(tmp_path):
    path = results(
        tmp_path,
        [
            entity("captures/2026-12-01/A1_2026-12-01-22-00-05.png"),
            entity("captures/2026-12-01/A2_2026-12-01-22-00-06.png", area=None),  # the workflow failed there
            entity("captures/2026-12-01/B3_2026-12-01-22-00-07.png", area="big"),
            entity("elsewhere/B3_2026-12-01-22-00-07.png"),
            {"metadata": {}},
            entity("captures/2026-12-01/A1_2026-12-01-22-00-05.png", 12),
        ],
    )
    with pytest.raises(BadInput) as error:
        read_plantcv_areas(path, tmp_path / "captures")
    found = problems(error)
    assert len(found) == 5, found
    assert all(p.startswith(f"{path}: [entities[") for p in found)
    assert "[entities[1] 2026-12-01/A2_2026-12-01-22-00-06.png]: no area" in found[0]
    assert "[entities[2] 2026-12-01/B3_2026-12-01-22-00-07.png] area.value = 'big'" in found[1]
    assert "image = 'elsewhere/B3_2026-12-01-22-00-07.png': is not inside the captures folder" in found[2]
    assert "[entities[4]]: has no metadata.image.value" in found[3]
    assert "[entities[5]] image = '2026-12-01/A1_2026-12-01-22-00-05.png': measured twice" in found[4]


def test_joined_rows_get_plantcv_areas_at_their_own_scale():
    rows = [
        {"image": "n/A1.png", "area_px": 400, "area_mm2": 100.0},
        {"image": "n/A2.png", "area_px": 400, "area_mm2": None},
        {"image": "n/B3.png", "area_px": 0, "area_mm2": 0.0},
        {"image": "n/C4.png", "area_px": 10, "area_mm2": 2.5},
    ]
    joined = join_plantcv(rows, {"n/A1.png": 500, "n/A2.png": 300, "n/B3.png": 4})
    assert [(r["plantcv_area_px"], r["plantcv_area_mm2"]) for r in joined] == [
        (500, 125.0),
        (300, None),
        (4, None),
        (None, None),
    ]
    assert joined[0]["area_px"] == 400 and "plantcv_area_px" not in rows[0]
