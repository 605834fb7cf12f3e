"""The packages stand on each other in one order: validation at the bottom,
then rig, selfcam_data, selfcam_jax and scheduler; none imports one above it."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("validation", "rig", "selfcam_data", "selfcam_jax", "scheduler", "bench")
# What each package may import of ours (besides itself).
ALLOWED = {
    "validation": set(),
    "rig": {"validation"},
    "selfcam_data": {"validation", "rig"},
    "selfcam_jax": {"validation", "rig", "selfcam_data"},
}


def imported_packages(path: Path) -> set[str]:
    """Our top-level packages a module imports, wherever in it the import stands."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & set(OURS)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_package_imports_one_above_it(package):
    wrong = {
        str(path.relative_to(REPO)): sorted(imported_packages(path) - ALLOWED[package] - {package})
        for path in sorted((REPO / package).rglob("*.py"))
    }
    assert {name: above for name, above in wrong.items() if above} == {}


def test_the_capture_protocol_needs_no_terminal():
    check = (
        "import sys, selfcam_data.collect; "
        "print(sorted(m for m in ('termios', 'tty', 'selfcam_data.collect_ui') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True, cwd=REPO)
    assert done.stdout.strip() == "[]"
