"""JAX vs PyTorch per-frame CPU inference latency (SPEC §10); the same as
``selfcam bench inference`` (see docs/networks.md). Run from the repo root:

    .venv/bin/python bench/inference.py [--json] [--models resnet50,...]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scheduler.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", "inference", *sys.argv[1:]]))
