"""The plant roster: one ``[[plant]]`` table per plant (TOML).

The lab edits it by hand or with ``selfcam roster add|edit|remove``; edits go
through tomlkit so comments and order are kept, and every edit is validated in
full before the file is (atomically) replaced, so a failed edit never rewrites it.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import tomlkit

from rig.files import atomic_write_text
from rig.gimbals.base import GimbalLimits
from rig.zoom import Z_MAX
from validation.problems import ProblemList, bad_input
from validation.toml import Field, KeyLines, check_table, in_range, matches, parse_toml, read_toml

ID_PATTERN = re.compile(r"^[A-Za-z0-9-]+$")

PLANT_FIELDS: dict[str, Field] = {
    "id": Field(
        (str,),
        required=True,
        check=matches(ID_PATTERN, "letters, digits and '-' only ([A-Za-z0-9-]+): it becomes part of file names"),
    ),
    "name": Field((str,), required=True),
    "pan": Field((int, float), required=True, allowed="a number of degrees"),
    "tilt": Field((int, float), required=True, allowed="a number of degrees"),
    "zoom": Field((int,), required=True, check=in_range(0, Z_MAX), allowed=f"an integer zoom level 0..{Z_MAX}"),
    "species": Field((str,), default=""),
    "treatment": Field((str,), default=""),
    "notes": Field((str,), default=""),
    "enabled": Field((bool,), default=True),
}


@dataclass(frozen=True)
class Plant:
    id: str
    name: str
    pan: float
    tilt: float
    zoom: int
    species: str = ""
    treatment: str = ""
    notes: str = ""
    enabled: bool = True

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Roster:
    path: Path
    plants: tuple[Plant, ...]

    @property
    def enabled(self) -> list[Plant]:
        return [p for p in self.plants if p.enabled]

    def get(self, plant_id: str) -> Plant:
        for plant in self.plants:
            if plant.id == plant_id:
                return plant
        raise bad_input(self.path, f"no plant with id {plant_id!r}; ids: {', '.join(p.id for p in self.plants)}")


def load_roster(path: str | Path, limits: GimbalLimits) -> Roster:
    data, text = read_toml(path)
    return Roster(Path(path), tuple(check_roster(data, text, str(path), limits)))


def check_roster(data: dict[str, Any], text: str, source: str, limits: GimbalLimits) -> list[Plant]:
    """Every problem in a parsed roster, or its plants."""
    problems = ProblemList(source)
    lines = KeyLines(text)
    for key in data:
        if key != "plant":
            problems.add(
                "unknown top-level key; a roster holds only [[plant]] tables",
                key=key,
                line=lines.table_line(key) or lines.key_line("", 0, key),
            )
    tables = data.get("plant", [])
    if not isinstance(tables, list):
        problems.add("must be an array of tables, written [[plant]]", key="plant")
        tables = []
    plants, first_line_of = [], {}
    for index, table in enumerate(tables):
        if not isinstance(table, dict):
            problems.add("each plant must be a [[plant]] table", key="plant", value=table)
            continue
        item = table.get("id") if isinstance(table.get("id"), str) else f"plant #{index + 1}"
        checked = check_table(table, PLANT_FIELDS, problems, lines, "plant", index, item)
        _check_limits(checked, limits, problems, lines, index, item)
        plant_id = checked.get("id")
        if plant_id in first_line_of:
            problems.add(
                f"duplicate id (first used at line {first_line_of[plant_id]}); ids must be unique",
                line=lines.key_line("plant", index, "id"),
                item=item,
                key="id",
                value=plant_id,
            )
        elif plant_id is not None:
            first_line_of[plant_id] = lines.key_line("plant", index, "id")
        if all(key in checked for key in PLANT_FIELDS):
            plants.append(Plant(**{key: checked[key] for key in PLANT_FIELDS}))
    problems.raise_if_any()
    return plants


def _check_limits(
    checked: dict[str, Any], limits: GimbalLimits, problems: ProblemList, lines: KeyLines, index: int, item: str
) -> None:
    for key, low, high in (("pan", limits.pan_min, limits.pan_max), ("tilt", limits.tilt_min, limits.tilt_max)):
        value = checked.get(key)
        if value is not None and not low <= value <= high:
            problems.add(
                f"outside the site's limits: allowed {low}..{high} degrees",
                line=lines.key_line("plant", index, key),
                item=item,
                key=key,
                value=value,
            )
            del checked[key]


# -- editing ------------------------------------------------------------------------------


def add_plant(path: str | Path, limits: GimbalLimits, values: dict[str, Any]) -> Plant:
    document = _load_document(path)
    table = tomlkit.table()
    for key in PLANT_FIELDS:
        if key in values and values[key] is not None:
            table[key] = values[key]
    document.setdefault("plant", tomlkit.aot()).append(table)
    _save_checked(path, document, limits)
    return load_roster(path, limits).get(values["id"])


def edit_plant(path: str | Path, limits: GimbalLimits, plant_id: str, changes: dict[str, Any]) -> Plant:
    document = _load_document(path)
    table = _find_table(document, path, plant_id)
    for key, value in changes.items():
        table[key] = value
    _save_checked(path, document, limits)
    return load_roster(path, limits).get(changes.get("id", plant_id))


def remove_plant(path: str | Path, limits: GimbalLimits, plant_id: str) -> None:
    document = _load_document(path)
    tables = document.get("plant", [])
    table = _find_table(document, path, plant_id)
    tables.remove(table)
    _save_checked(path, document, limits)


def _load_document(path: str | Path) -> tomlkit.TOMLDocument:
    _, text = read_toml(path)  # syntax errors reported with their line
    return tomlkit.parse(text)


def _find_table(document: tomlkit.TOMLDocument, path: str | Path, plant_id: str):
    for table in document.get("plant", []):
        if table.get("id") == plant_id:
            return table
    ids = [str(t.get("id")) for t in document.get("plant", [])]
    raise bad_input(path, f"no plant with id {plant_id!r}; ids: {', '.join(ids) or '(none)'}")


def _save_checked(path: str | Path, document: tomlkit.TOMLDocument, limits: GimbalLimits) -> None:
    """Validate the edited roster as a whole; only a valid one replaces the file."""
    text = tomlkit.dumps(document)
    check_roster(parse_toml(text, str(path)), text, str(path), limits)
    atomic_write_text(path, text)
