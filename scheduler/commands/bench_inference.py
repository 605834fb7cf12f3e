"""`selfcam bench inference`: per-frame CPU latency of the JAX networks
against the same networks and weights in PyTorch (selfcam_jax.bench_inference).
PyTorch is the optional ``bench`` extra: without it the command says how to
install it and exits 2, as for any other missing input."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import TYPE_CHECKING

from validation.problems import ProblemList, bad_input

if TYPE_CHECKING:  # imported where used, so that `--help` does not load JAX
    from selfcam_jax.bench_inference import BenchSettings

NAME = "inference"
HELP = """JAX vs PyTorch per-frame CPU latency of the networks (batch 1, warm).

The JAX networks against the same architecture with the same (random) weights
in PyTorch, timed in one run.
Rows: saliency (PFA-ResNet-50) + ResNet-101, ResNet-101, ResNet-50, MobileNetV2
at 224×224. JAX runs as a policy does, BatchNorm folded into the convolutions
and freed memory kept for the next call; the unfolded net (as trained) is
timed beside it. ratio = JAX ms / PyTorch ms
(below 1: JAX is faster). Needs torch (pip install -e '.[bench]').

examples:
  selfcam bench inference
  selfcam bench inference --json > inference.json
  selfcam bench inference --models mobilenet_v2 --size 160 --rounds 5"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from selfcam_jax.bench_inference import MODELS, BenchSettings

    defaults = BenchSettings()
    parser.add_argument(
        "--json",
        action="store_true",
        help="print a JSON list, one object per model (model, jax_ms, torch_ms, ratio, jax_unfolded_ms, params, ...)",
    )
    parser.add_argument(
        "--models", default=",".join(MODELS), help=f"comma-separated rows to run (default: all of {', '.join(MODELS)})"
    )
    parser.add_argument("--size", type=int, default=defaults.size, help="input height and width")
    parser.add_argument(
        "--width", type=float, default=defaults.width, help="width multiplier of every network (1 = the real networks)"
    )
    parser.add_argument("--frames", type=int, default=defaults.frames, help="timed frames per framework per round")
    parser.add_argument("--rounds", type=int, default=defaults.rounds, help="alternating JAX / PyTorch rounds")
    parser.add_argument(
        "--plain-xla",
        action="store_true",
        help="compile with XLA's default options (without sending every convolution to YNNPACK)",
    )
    parser.add_argument(
        "--xla-convs",
        action="store_true",
        help="run the folded nets' convolutions as XLA's own convolutions, not as matrix products or by Winograd",
    )
    parser.add_argument(
        "--release-memory",
        action="store_true",
        help="leave glibc's malloc as it is (it gives freed blocks over 32 MiB back to the kernel) instead of"
        " keeping freed memory for the next call, as a policy does",
    )


def _settings(args: argparse.Namespace) -> tuple[list[str], BenchSettings]:
    from selfcam_jax.bench_inference import MODELS, BenchSettings

    problems = ProblemList("command line")
    names = [name.strip() for name in args.models.split(",") if name.strip()]
    for name in names:
        if name not in MODELS:
            problems.add(f"unknown model; choose from {', '.join(MODELS)}", key="--models", value=name)
    if not names:
        problems.add("name at least one model", key="--models", value=args.models)
    if args.size < 32:
        problems.add("must be at least 32 (the networks downsample 32×)", key="--size", value=args.size)
    if args.width <= 0:
        problems.add("must be positive", key="--width", value=args.width)
    for key in ("frames", "rounds"):
        if getattr(args, key) < 1:
            problems.add("must be at least 1", key=f"--{key}", value=getattr(args, key))
    problems.raise_if_any()
    return names, BenchSettings(
        size=args.size,
        width=args.width,
        frames=args.frames,
        rounds=args.rounds,
        ynn=not args.plain_xla,
        matmul_convs=not args.xla_convs,
        keep_memory=not args.release_memory,
    )


def run(args: argparse.Namespace) -> int:
    names, settings = _settings(args)
    if "torch" not in sys.modules:
        # PyTorch's OpenMP workers spin while they wait; on a shared machine
        # they then lose their time slices (10x slower at load 10 on 2 cores).
        # Sleeping is its best setting there; OMP_WAIT_POLICY=ACTIVE overrides.
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        import torch  # noqa: F401  (the reference side of every row)
    except ImportError:
        raise bad_input(
            "python environment", "the PyTorch reference needs torch: pip install -e '.[bench]'", key="torch"
        ) from None
    from tqdm import tqdm

    from selfcam_jax.bench_inference import MODELS, benchmark_model, format_table

    rows = [
        benchmark_model(MODELS[name], settings)
        for name in tqdm(names, desc="bench inference", unit="model", file=sys.stderr)
    ]
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))
    return 0
