"""Variants of the conftest test site that the night, service, report and
notebook tests share: 320×180 frames (a quarter of the rendering, the same
bench) and a roster of six pots."""

from __future__ import annotations

from pathlib import Path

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
