"""The site config is checked like the roster: every problem, with its line."""

from __future__ import annotations

import pytest

from scheduler.site import load_site
from tests.conftest import SITE_TEMPLATE
from validation.problems import BadInput


def problems(tmp_path, text: str) -> list[str]:
    path = tmp_path / "site.toml"
    path.write_text(text)
    with pytest.raises(BadInput) as error:
        load_site(path)
    return [str(p) for p in error.value.problems]


def test_the_example_site_loads(example_configs):
    site = load_site(example_configs)
    assert site.is_simulated and site.limits.pan_max == 60.0 and site.roster_path.name == "roster.example.toml"
    assert str(site.timezone) == "Europe/London"


def test_every_problem_is_named(tmp_path):
    text = (
        SITE_TEMPLATE.replace('"Europe/London"', '"Mars/Olympus"')
        .replace('backend = "sim"\npan_min', 'backend = "stepper"\npan_min')
        .replace("width = 640", "width = 'wide'")
        + "\n[lens]\nf = 12\n"
    )
    found = problems(tmp_path, text)
    assert any(":5: [site] timezone = 'Mars/Olympus': must be an IANA timezone name" in m for m in found)
    assert any("[gimbal] backend = 'stepper': must be one of: sim, grbl, sketch" in m for m in found)
    assert any("[camera] width = 'wide': must be an integer, not str" in m for m in found)
    assert any("lens: unknown section; allowed: [site], [gimbal]" in m for m in found)


def test_limits_must_be_ordered_and_real_gimbals_need_a_port(tmp_path):
    text = SITE_TEMPLATE.replace("pan_min = -60.0", "pan_min = 70.0").replace(
        'backend = "sim"\npan_min', 'backend = "grbl"\npan_min'
    )
    found = problems(tmp_path, text)
    assert any("[gimbal] pan_min = 70.0: pan_min must be below pan_max" in m for m in found)
    assert any("the grbl gimbal needs a serial port" in m for m in found)


def test_missing_site_table(tmp_path):
    assert any("missing the [site] table" in m for m in problems(tmp_path, "[gimbal]\nbackend = 'sim'\n"))
