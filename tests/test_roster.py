"""The roster: every kind of bad roster is reported, one message per problem
with its line, exit code 2, and edits keep comments and never half-write."""

from __future__ import annotations

from pathlib import Path

import pytest

from rig.gimbals.base import GimbalLimits
from scheduler import roster as roster_file
from scheduler.cli import main
from validation.problems import BadInput

LIMITS = GimbalLimits(-60, 60, -70, 10)
GOOD = """# header comment
[[plant]]
id = "A1"
name = "first"  # inline comment
pan = -15.0
tilt = -38.0
zoom = 4
"""


def problems_of(tmp_path: Path, text: str) -> list[str]:
    path = tmp_path / "roster.toml"
    path.write_text(text)
    with pytest.raises(BadInput) as error:
        roster_file.load_roster(path, LIMITS)
    return [str(p) for p in error.value.problems]


def test_a_good_roster_loads(tmp_path):
    path = tmp_path / "roster.toml"
    path.write_text(GOOD)
    roster = roster_file.load_roster(path, LIMITS)
    assert [p.id for p in roster.plants] == ["A1"]
    assert roster.plants[0].enabled and roster.plants[0].species == ""


def test_toml_syntax_error_names_the_line(tmp_path):
    (message,) = problems_of(tmp_path, GOOD + "zoom = \n")
    assert "roster.toml:8:" in message and "TOML syntax error" in message


def test_duplicate_id(tmp_path):
    (message,) = problems_of(tmp_path, GOOD + GOOD.replace("# header comment\n", ""))
    assert ":9: [A1] id = 'A1': duplicate id (first used at line 3)" in message


def test_bad_id(tmp_path):
    (message,) = problems_of(tmp_path, GOOD.replace('"A1"', '"A 1/x"'))
    assert ":3: [A 1/x] id = 'A 1/x': must be letters, digits and '-'" in message


def test_pan_and_tilt_outside_the_site_limits(tmp_path):
    messages = problems_of(tmp_path, GOOD.replace("-15.0", "75.0").replace("-38.0", "-80.0"))
    assert any(":5: [A1] pan = 75.0: outside the site's limits: allowed -60..60" in m for m in messages)
    assert any(":6: [A1] tilt = -80.0: outside the site's limits: allowed -70..10" in m for m in messages)


def test_wrong_types(tmp_path):
    messages = problems_of(tmp_path, GOOD.replace("-15.0", '"left"').replace("zoom = 4", "zoom = 2.5"))
    assert any("[A1] pan = 'left': must be a number of degrees, not str" in m for m in messages)
    assert any(":7: [A1] zoom = 2.5: must be an integer zoom level 0..16" in m for m in messages)


def test_missing_and_unknown_keys(tmp_path):
    messages = problems_of(tmp_path, GOOD.replace("zoom = 4\n", 'colour = "green"\n'))
    assert any(":2: [A1] zoom: missing required key 'zoom'" in m for m in messages)
    assert any(":7: [A1] colour = 'green': unknown key in [plant]; allowed: id, name" in m for m in messages)


def test_every_problem_is_reported_at_once(tmp_path):
    text = GOOD + GOOD.replace("# header comment\n", "").replace("-15.0", "99").replace('"A1"', '"B 2"')
    assert len(problems_of(tmp_path, text + "[extra]\nx = 1\n")) == 3


def test_validate_cli_exits_2_and_prints_each_problem(tmp_path, capsys, sim_site):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("-15.0", "99").replace("zoom = 4", "zoom = 40"))
    assert main(["roster", "validate", str(bad), "--site", str(sim_site)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith(f"error: {bad}:") for line in err)


def test_night_refuses_a_bad_roster_and_runs_nothing(tmp_path, sim_site, capsys):
    roster = sim_site.parent / "roster.toml"
    roster.write_text(roster.read_text().replace('"B3"', '"A1"'))
    assert main(["night", "--site", str(sim_site), "--quiet"]) == 2
    assert "duplicate id" in capsys.readouterr().err
    assert not (sim_site.parent / "captures").exists()


def test_edits_keep_comments_and_order(tmp_path):
    path = tmp_path / "roster.toml"
    path.write_text(GOOD)
    roster_file.add_plant(path, LIMITS, {"id": "B2", "name": "new", "pan": 1.0, "tilt": -20.0, "zoom": 2})
    roster_file.edit_plant(path, LIMITS, "A1", {"pan": -14.5, "notes": "nudged"})
    text = path.read_text()
    assert "# header comment" in text and "# inline comment" in text
    assert text.index('"A1"') < text.index('"B2"')
    plants = roster_file.load_roster(path, LIMITS).plants
    assert plants[0].pan == -14.5 and plants[0].notes == "nudged" and plants[1].id == "B2"
    roster_file.remove_plant(path, LIMITS, "B2")
    assert [p.id for p in roster_file.load_roster(path, LIMITS).plants] == ["A1"]


@pytest.mark.parametrize(
    "edit",
    [
        lambda path: roster_file.edit_plant(path, LIMITS, "A1", {"pan": 500.0}),
        lambda path: roster_file.add_plant(
            path, LIMITS, {"id": "A1", "name": "dup", "pan": 0.0, "tilt": 0.0, "zoom": 0}
        ),
        lambda path: roster_file.add_plant(
            path, LIMITS, {"id": "bad id", "name": "x", "pan": 0.0, "tilt": 0.0, "zoom": 0}
        ),
        lambda path: roster_file.remove_plant(path, LIMITS, "nope"),
    ],
)
def test_a_failed_edit_never_rewrites_the_file(tmp_path, edit):
    path = tmp_path / "roster.toml"
    path.write_text(GOOD)
    before = path.stat().st_mtime_ns
    with pytest.raises(BadInput):
        edit(path)
    assert path.read_text() == GOOD and path.stat().st_mtime_ns == before
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_roster_cli_add_edit_list_remove(tmp_path, sim_site, capsys):
    roster = str(sim_site.parent / "roster.toml")
    site = ["--site", str(sim_site)]
    assert (
        main(
            [
                "roster",
                "add",
                "--roster",
                roster,
                *site,
                "--id",
                "C1",
                "--name",
                "Tomato #1",
                "--pan",
                "20",
                "--tilt",
                "-30",
                "--zoom",
                "5",
                "--species",
                "Solanum lycopersicum",
            ]
        )
        == 0
    )
    assert main(["roster", "edit", "C1", "--roster", roster, *site, "--disable", "--notes", "resting"]) == 0
    assert main(["roster", "list", roster, *site]) == 0
    listing = capsys.readouterr().out
    assert "C1" in listing and "Tomato #1" in listing and " no " in listing
    assert main(["roster", "remove", "C1", "--roster", roster, *site]) == 0
    assert main(["roster", "edit", "C1", "--roster", roster, *site, "--pan", "1"]) == 2
