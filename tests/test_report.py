"""`selfcam report`: one HTML page for a night, and the PlantCV workflow template."""

from __future__ import annotations

import datetime as dt
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from bench.faults import Fault
from bench.soak import DiskGauge, MisbehavingPolicy, faulty_rigs
from scheduler.cli import main
from scheduler.roster import load_roster
from scheduler.runner import NightHooks, NightRequest, run_night
from scheduler.site import load_site
from tests.conftest import REPO
from tests.night_sites import shrink

NIGHT = dt.date(2026, 12, 8)
VOID = {"meta", "img", "br", "hr", "input", "link"}


class TagBalance(HTMLParser):
    """Fails on a closing tag that does not match the open one."""

    def __init__(self):
        super().__init__()
        self.open: list[str] = []
        self.images = 0

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images += 1
            assert dict(attrs)["src"].startswith("data:image/jpeg;base64,")
        if tag not in VOID:
            self.open.append(tag)

    def handle_endtag(self, tag):
        assert self.open and self.open.pop() == tag, (tag, self.open[-3:])


@pytest.fixture
def eventful_night(sim_site: Path) -> Path:
    """A night on the 320×180 test bench with a model that returns NaN, a
    camera dropout retried, a disk that fills after the first plant (the night
    stops), and the rerun that completes it."""
    site = load_site(shrink(sim_site))
    request = NightRequest(site, load_roster(site.roster_path, site.limits), NIGHT, 7)
    hooks = NightHooks(
        build_rig=faulty_rigs([Fault("dropout", at_call=2)], [], []),
        wrap_policy=lambda p: MisbehavingPolicy(p, "nan"),
        free_bytes=DiskGauge(passes=1),
    )
    assert run_night(request, hooks=hooks).progress.stopped == "disk"
    assert run_night(request).complete
    return sim_site


def test_the_report_shows_every_plant_its_steps_and_what_went_wrong(eventful_night, capsys):
    assert main(["report", "--night", NIGHT.isoformat(), "--site", str(eventful_night)]) == 0
    out = eventful_night.parent / "captures" / "reports" / f"{NIGHT}.html"
    assert f"{out}: 3 images, 0 failed attempts, consistent" in capsys.readouterr().out
    page = out.read_text()
    balance = TagBalance()
    balance.feed(page)
    assert balance.open == [] and balance.images == 3  # the contact sheet, embedded
    for plant in ("A1", "A2", "B3"):
        assert f"<b>{plant}</b>" in page and f"<summary>{plant}:" in page  # sheet caption and its steps
    assert page.count("fallback classical") >= 1 and "non-finite" in page  # the model's NaN and the fallback
    assert "injected dropout" in page and "try 2 after 2 s" in page  # the camera retry
    assert "<td>stopped</td><td></td><td>disk: only 1 MB free" in page and "run taken up again (was stopped)" in page
    assert "The night&#x27;s files are consistent" in page or "The night's files are consistent" in page
    assert not list((out.parent.parent / NIGHT.isoformat()).glob("*.html"))  # nothing in the night's folder


def test_a_night_with_no_record_is_bad_input_listing_the_nights_that_have_one(eventful_night, capsys):
    captures = eventful_night.parent / "captures"
    assert main(["report", "--night", "2026-12-09", "--captures", str(captures)]) == 2
    assert "nothing recorded for this night; nights on record: 2026-12-08" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["report", "--night", "08/12/2026", "--captures", str(captures)])
    assert exit_.value.code == 2


def test_the_report_names_plants_never_reached_when_a_night_stopped(sim_site, capsys):
    site = load_site(shrink(sim_site))
    request = NightRequest(site, load_roster(site.roster_path, site.limits), NIGHT, 7)
    run_night(request, hooks=NightHooks(free_bytes=DiskGauge(passes=1)))
    out = sim_site.parent / "night.html"
    assert main(["report", "--night", NIGHT.isoformat(), "--site", str(sim_site), "--out", str(out)]) == 0
    page = out.read_text()
    assert page.count("not imaged") == 2 and "the run stopped (disk)" in page


# -- PlantCV --------------------------------------------------------------------------------------


def test_the_plantcv_template_parses_selfcam_file_names(eventful_night):
    """PlantCV's filename parser (plantcv.parallel.parsers): a single-character
    delimiter splits the name without its extension, the pieces must be as
    many as filename_metadata, and the timestamp parses with timestampformat;
    files under hidden folders are skipped, and only imgformat is read."""
    config = json.loads((REPO / "configs" / "plantcv.json").read_text())
    assert config["filename_metadata"] == ["id", "timestamp"] and config["delimiter"] == "_"
    assert config["timestampformat"] == "%Y-%m-%d-%H-%M-%S" and config["imgformat"] == "png"
    assert config["include_all_subdirs"] is True
    assert (REPO / config["workflow"]).is_file()
    assert set(config["filename_metadata"]) <= set(config["metadata_terms"])
    captures = eventful_night.parent / "captures"
    images = [
        p
        for p in captures.rglob(f"*.{config['imgformat']}")
        if not re.search(r"/\.\w", str(p.relative_to(captures.parent)))
    ]
    assert len(images) == 3  # the report wrote no PNG for PlantCV to trip over
    for image in images:
        parts = image.stem.split(config["delimiter"])
        meta = dict(zip(config["filename_metadata"], parts))
        assert len(parts) == len(config["filename_metadata"])
        taken = dt.datetime.strptime(meta["timestamp"], config["timestampformat"])
        assert meta["id"] in ("A1", "A2", "B3") and taken.date() == NIGHT
