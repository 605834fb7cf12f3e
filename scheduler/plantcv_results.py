"""PlantCV's areas beside selfcam's: what configs/plantcv_workflow.py measured
(the results JSON of ``plantcv-run-workflow --config configs/plantcv.json``),
keyed by each image's path in the captures folder as the manifest's ``image``
column names it (docs/conventions.md, Captures and file names), and joined
onto traits rows. See docs/plantcv.md."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from validation.problems import ProblemList, bad_input

AREA = "area"  # the trait pcv.analyze.size records, in pixels


def read_plantcv_areas(results_json: Path, captures: Path) -> dict[str, int]:
    """{image path relative to ``captures``: PlantCV's area in pixels}. Raises
    BadInput naming the file and entry for a missing or unreadable file, one
    that is not PlantCV's results, or an entry without one area for an image
    inside ``captures`` (a workflow that failed on an image leaves its entry
    without observations)."""
    entities = _entities(results_json)
    problems = ProblemList(str(results_json))
    areas: dict[str, int] = {}
    where: dict[str, int] = {}
    for number, entity in enumerate(entities):
        image = _image(entity, number, results_json, captures, problems)
        area = _area(entity, number, image, problems) if image is not None else None
        if image is None or area is None:
            continue
        if image in areas:
            problems.add(
                f"measured twice, also in entities[{where[image]}]: one run per results file (PlantCV's append: false)",
                item=f"entities[{number}]",
                key="image",
                value=image,
            )
        areas[image], where[image] = area, number
    problems.raise_if_any()
    return areas


def join_plantcv(rows: list[dict], areas: dict[str, int]) -> list[dict]:
    """The traits rows, each with ``plantcv_area_px`` (None where PlantCV did
    not measure its image) and ``plantcv_area_mm2``: PlantCV's pixels at the
    row's own scale (``area_mm2 / area_px``), None where that is unknown."""
    return [_joined(row, areas.get(row["image"])) for row in rows]


def _joined(row: dict, plantcv_px: int | None) -> dict:
    known = plantcv_px is not None and row["area_mm2"] is not None and row["area_px"]
    mm2 = plantcv_px * row["area_mm2"] / row["area_px"] if known else None
    return {**row, "plantcv_area_px": plantcv_px, "plantcv_area_mm2": mm2}


def _entities(results_json: Path) -> list[Any]:
    try:
        document = json.loads(results_json.read_text())
    except FileNotFoundError:
        raise bad_input(results_json, "no such file: give the JSON that plantcv-run-workflow wrote") from None
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise bad_input(results_json, f"cannot be read as JSON ({error})") from None
    if not isinstance(document, dict) or not isinstance(document.get("entities"), list):
        raise bad_input(
            results_json, "not PlantCV results: expected plantcv-run-workflow's JSON, an object with an 'entities' list"
        )
    return document["entities"]


def _image(entity: Any, number: int, results_json: Path, captures: Path, problems: ProblemList) -> str | None:
    """The entry's image relative to ``captures``; a relative path in the JSON
    is relative to the JSON's folder, where plantcv-run-workflow ran."""
    item = f"entities[{number}]"
    try:
        value = entity["metadata"]["image"]["value"]
    except (KeyError, TypeError):
        problems.add("has no metadata.image.value: not an entry of PlantCV's results", item=item)
        return None
    if not (isinstance(value, list) and len(value) == 1 and isinstance(value[0], str)):
        problems.add("must name one image file", item=item, key="metadata.image.value", value=value)
        return None
    path = Path(value[0]) if Path(value[0]).is_absolute() else results_json.parent / value[0]
    try:
        return path.resolve().relative_to(captures.resolve()).as_posix()
    except ValueError:
        problems.add(f"is not inside the captures folder {captures}", item=item, key="image", value=value[0])
        return None


def _area(entity: Any, number: int, image: str, problems: ProblemList) -> int | None:
    """The one sample's area: configs/plantcv_workflow.py measures one plant an image."""
    item = f"entities[{number}] {image}"
    observations = entity.get("observations") if isinstance(entity, dict) else None
    samples = [s for s in observations.values() if isinstance(s, dict) and AREA in s] if observations else []
    if len(samples) != 1:
        found = "no" if not samples else f"{len(samples)} samples with an"
        problems.add(f"{found} {AREA}: the workflow must measure one plant an image (did it fail here?)", item=item)
        return None
    value = samples[0][AREA].get("value") if isinstance(samples[0][AREA], dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
        problems.add("must be a number of pixels, 0 or more", item=item, key=f"{AREA}.value", value=value)
        return None
    return round(value)
