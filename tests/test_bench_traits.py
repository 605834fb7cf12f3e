"""bench.traits images the soak's nights into its own folder: never on top of earlier captures."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO


def test_it_refuses_to_image_into_a_folder_that_holds_captures(tmp_path):
    night = tmp_path / "2026-12-01"
    night.mkdir()
    (night / "A1_2026-12-01-22-00-00.png").write_bytes(b"")  # an earlier run's image
    done = subprocess.run(
        [sys.executable, "-m", "bench.traits", "--out", str(tmp_path), "--nights", "1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2
    assert str(tmp_path) in done.stderr and "--captures" in done.stderr
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["A1_2026-12-01-22-00-00.png"]
