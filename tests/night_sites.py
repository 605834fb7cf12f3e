"""Variants of the conftest test site that the night, service, report and
notebook tests share: 320×180 frames (a quarter of the rendering, the same
bench), a roster of six pots, the bench imaged night after night, and the real
Arabidopsis series as a captures folder."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from pathlib import Path

import cv2

from scheduler.captures import CaptureStore, row_from_sidecar
from scheduler.roster import load_roster
from scheduler.runner import NightRequest, run_night
from scheduler.site import load_site
from tests.conftest import ROSTER_TEMPLATE, SITE_TEMPLATE, shared_data

SOWN = dt.date(2026, 12, 1)

SIX_PLANTS = "".join(
    f'\n[[plant]]\nid = "P{i}"\nname = "pot {i}"\npan = {-15 + 8 * i}.0\ntilt = -33.0\nzoom = 4\n' for i in range(6)
)


def small_frames(site_text: str) -> str:
    """The test site's config text at 320×180, the focal length scaled with it."""
    text = site_text.replace("width = 640", "width = 320").replace("height = 360", "height = 180")
    return text.replace("focal_px = 1600.0", "focal_px = 800.0")


def shrink(site_path: Path) -> Path:
    site_path.write_text(small_frames(site_path.read_text()))
    return site_path


def imaged_nights(folder: Path, days: Iterable[int], site_text: str | None = None) -> Path:
    """The 3-plant test bench (at 320×180 unless ``site_text`` says otherwise)
    imaged by the night code on each of ``days`` (days after sowing, the plants
    grown that long); returns the captures folder, beside its site.toml."""
    (folder / "site.toml").write_text(site_text or small_frames(SITE_TEMPLATE))
    (folder / "roster.toml").write_text(ROSTER_TEMPLATE)
    site = load_site(folder / "site.toml")
    roster = load_roster(site.roster_path, site.limits)
    for day in days:
        assert run_night(NightRequest(site, roster, SOWN + dt.timedelta(days=day), day)).complete
    return site.output


def real_series(folder: Path) -> Path:
    """The Danforth photos as selfcam captures: one plant, one image a day."""
    store = CaptureStore(folder)
    for photo in sorted(shared_data("arabidopsis-topview").glob("*.jpg")):
        taken = dt.datetime.strptime(photo.name.split("_")[2], "%Y-%m-%d-%H-%M").replace(tzinfo=dt.UTC)
        paths = store.paths(taken.date(), "arabidopsis-17", taken)
        sidecar = {
            "plant_id": "arabidopsis-17",
            "night": taken.date().isoformat(),
            "time": taken.isoformat(),
            "status": "converged",
            "zoom": 0,
            "source": photo.name,
        }
        store.save(paths, cv2.imread(str(photo)), sidecar)
        store.append(row_from_sidecar(sidecar, store.relative(paths.image), store.relative(paths.sidecar)))
    return store.root
