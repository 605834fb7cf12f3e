"""Per-plant outcome files of the photo benchmark, and the runs that changed
between two of them: a real (short) benchmark run on the training plants."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from bench import outcomes
from bench.failures import REASONS
from bench.photo_loop import main
from rig.sim.photo_plants import plant_series

SITE = str(Path(__file__).resolve().parents[1] / "configs" / "site.example.toml")
SHORT_RUN = [
    "--site",
    SITE,
    "--plants",
    "train",
    "--policies",
    "classical",
    "--seeds",
    "101",
    "--days",
    "0",
    "--views",
    "0",
]


def row(run: str, centred: bool = True, moves: int = 2) -> dict[str, object]:
    return {
        "policy": "classical",
        "run": run,
        "centred": centred,
        "framed": True,
        "success": centred,
        "within_4": centred and moves <= 4,
        "leaf_cut": False,
        "fits_at_zero": True,
        "wrong_subject": False,
        "moves": moves,
    }


def written(tmp_path: Path, name: str, rows: list[dict[str, object]]) -> Path:
    path = tmp_path / name
    path.write_text(outcomes.to_csv(rows))
    return path


def test_the_changes_name_each_run_and_what_moved(tmp_path: Path):
    before = outcomes.read_outcomes(written(tmp_path, "a.csv", [row("101-d0-A1"), row("101-d0-A2"), row("101-d0-B1")]))
    after = outcomes.read_outcomes(
        written(tmp_path, "b.csv", [row("101-d0-A1"), row("101-d0-A2", centred=False, moves=6), row("102-d0-A1")])
    )
    assert outcomes.changes(before, after) == [
        "classical 101-d0-A2: centred True → False, success True → False, within_4 True → False, moves 2 → 6",
        "1 run(s) not in the older file",
        "1 run(s) of the older file not run this time",
    ]
    assert outcomes.changes(before, before) == []


def test_a_run_belongs_to_its_world_seeds_placement_of_the_plant_on_every_night():
    assert outcomes.placement("101-d14-A1") == outcomes.placement("101-d0-A1") == "101-A1"
    assert outcomes.placement("101-d0-A1") != outcomes.placement("102-d0-A1")


def test_the_interval_resamples_placements_not_nights():
    # Two placements, three nights each: one always framed, one never. As six
    # independent runs the share would look pinned near 50 %; as two plants it
    # could as well be 0 % or 100 %.
    runs = [(f"101-d{day}-A1", 1.0) for day in (0, 7, 14)] + [(f"101-d{day}-A2", 0.0) for day in (0, 7, 14)]
    assert outcomes.interval(runs) == (0.0, 1.0)
    many = [(f"{seed}-d0-A1", float(seed % 2)) for seed in range(100, 300)]
    low, high = outcomes.interval(many)
    assert 0.41 < low < 0.5 < high < 0.59  # about ±7 points for 200 placements at 50 %
    assert outcomes.interval([("101-d0-A1", 1.0)] * 3) == (1.0, 1.0)


def test_the_change_between_two_files_is_paired_by_run(tmp_path: Path):
    runs = [f"{seed}-d0-A1" for seed in range(101, 121)]
    before = outcomes.read_outcomes(written(tmp_path, "a.csv", [row(run) for run in runs]))
    lost_two = [row(run, centred=index >= 2) for index, run in enumerate(runs)]
    after = outcomes.read_outcomes(written(tmp_path, "b.csv", lost_two))
    text = outcomes.change_in("within_4", before, after, "classical")
    assert text.startswith("-10 points (95 % interval -25 to +0; 20 runs, 20 placements)")
    assert outcomes.change_in("within_4", before, before, "classical").startswith("+0 points (95 % interval +0 to +0")


def test_a_file_without_a_column_or_with_a_run_twice_is_refused_by_name(tmp_path: Path):
    bad = tmp_path / "old.csv"
    bad.write_text("policy,run,centred\nclassical,101-d0-A1,True\n")
    with pytest.raises(outcomes.OutcomesFileError, match=r"old\.csv: no column framed, success"):
        outcomes.read_outcomes(bad)
    twice = written(tmp_path, "twice.csv", [row("101-d0-A1"), row("101-d0-A1")])
    with pytest.raises(outcomes.OutcomesFileError, match=r"twice\.csv, line 3: run 101-d0-A1 of policy classical"):
        outcomes.read_outcomes(twice)


def table_rows(table: str) -> dict[str, list[str]]:
    """The cells of a printed table's classical rows, by the row's name after "classical / "."""
    return {
        line.split(" | ")[0].removeprefix("| classical / "): line.removesuffix(" |").split(" | ")[1:]
        for line in table.splitlines()
        if line.startswith("| classical /")
    }


def test_the_benchmark_writes_its_outcomes_and_finds_no_change_on_the_same_run(tmp_path: Path, capsys):
    first, second = tmp_path / "first.csv", tmp_path / "second.csv"
    main([*SHORT_RUN, "--outcomes", str(first)])
    with first.open() as handle:
        rows = list(csv.DictReader(handle))
    assert [r["run"] for r in rows] == [f"101-d0-{plant}" for plant in ("A1", "A2", "A3", "A4", "B1", "B2", "B3", "B4")]
    assert {r["centred"] for r in rows} <= {"True", "False"} and all(r["moves"].isdigit() for r in rows)
    training = {f"{asset.source} ({asset.view})" for series in plant_series("train") for asset in series}
    assert {r["kind"] for r in rows} <= training
    by_kind, why = capsys.readouterr().out.split("By kind of plant")[1].split("Why the runs failed")
    counted = {kind: int(cells[0]) for kind, cells in table_rows(by_kind).items()}
    assert counted == {kind: sum(r["kind"] == kind for r in rows) for kind in {r["kind"] for r in rows}}
    failed = [r for r in rows if r["within_4"] == "False"]
    assert failed and all(r["why"] in REASONS for r in failed) and all(r["why"] == "" for r in rows if r not in failed)
    reasons = [sum(r["why"] == reason for r in failed) for reason in REASONS]
    assert [int(cell) for cell in table_rows(why)["all"]] == [len(failed), *reasons]
    main([*SHORT_RUN, "--outcomes", str(second), "--against", str(first)])
    out = capsys.readouterr().out
    assert f"Runs whose outcome changed against {first}:\n- none\n" in out
    assert "- classical: +0 points (95 % interval +0 to +0; 8 runs, 8 placements)" in out
    assert "over 8 plant placements" in out
    assert second.read_text() == first.read_text()  # the benchmark is deterministic


def test_a_missing_against_file_fails_before_the_run_with_exit_2(tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as stop:
        main([*SHORT_RUN, "--against", str(tmp_path / "nope.csv")])
    assert stop.value.code == 2
    assert "nope.csv: cannot read it" in capsys.readouterr().err


def test_a_camera_size_that_is_not_width_x_height_exits_2_naming_it(capsys):
    with pytest.raises(SystemExit) as stop:
        main([*SHORT_RUN, "--size", "1280by720"])
    assert stop.value.code == 2
    assert "'1280by720' is not WIDTHxHEIGHT" in capsys.readouterr().err
