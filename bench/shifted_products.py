"""The saliency net with and without shifted products (``nets.matmul_conv``):
the PFA net as a policy runs it on a CPU (BatchNorm folded, convolutions as
matrix products, freed memory kept), compiled twice, once with the shifted
products switched off (``MAX_SHIFTED = 0``: the convolutions past the
gathering limit go back to XLA), and called alternately in one process, so
both see the same load.

    .venv/bin/python -m bench.shifted_products                    # PFA-ResNet-50, 224×224
    .venv/bin/python -m bench.shifted_products --calls 60 --backbone resnet18 --size 112

Prints each side's median milliseconds per frame, the ratio (below 1: the
shifted products are faster), how far the two outputs differ, and the machine.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from selfcam_jax import machine
from selfcam_jax.bench_inference import BenchSettings, time_steps
from selfcam_jax.fold import fold_net
from selfcam_jax.nets import (
    build_saliency,
    inference_compiler_options,
    init_variables,
    keep_inference_memory,
    matmul_conv,
)
from selfcam_jax.nets.pfa import RESNETS


def compiled_sides(backbone: str, size: int, width: float) -> tuple[Callable[[], np.ndarray], Callable[[], np.ndarray]]:
    """(without, with) shifted products: each runs the folded net on one frame."""
    net = build_saliency(backbone, width)
    variables = init_variables(net, jax.random.key(1), 3, size)
    folded, folded_variables = fold_net(net, variables, 3, matmul_convs=True)
    frame = jnp.asarray(np.random.default_rng(0).normal(size=(1, size, size, 3)), jnp.float32)
    sides = []
    limit = matmul_conv.MAX_SHIFTED
    try:
        for shifted in (0, limit):
            matmul_conv.MAX_SHIFTED = shifted  # read while tracing, so each compilation keeps its own
            apply = jax.jit(folded.apply).lower(folded_variables, frame).compile(inference_compiler_options() or None)
            sides.append(lambda apply=apply: np.asarray(apply(folded_variables, frame)))
    finally:
        matmul_conv.MAX_SHIFTED = limit
    return sides[0], sides[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", choices=tuple(RESNETS), default="resnet50")
    parser.add_argument("--size", type=int, default=224, help="frame height and width (default 224)")
    parser.add_argument("--width", type=float, default=1.0, help="width multiplier of the net (default 1)")
    parser.add_argument("--calls", type=int, default=30, help="timed calls per side (default 30)")
    args = parser.parse_args(argv)
    if args.calls < 1 or args.size < 32 or args.width <= 0:
        print(
            "bench.shifted_products: --calls must be at least 1, --size at least 32, --width above 0", file=sys.stderr
        )
        return 2
    keep_inference_memory()  # as a policy runs
    without, with_shifted = compiled_sides(args.backbone, args.size, args.width)
    a, b = without(), with_shifted()
    difference = float(np.abs(a - b).max() / max(float(np.abs(a).max()), 1e-12))
    # one call per block, alternating, after one untimed call each
    alternating = BenchSettings(frames=1, rounds=args.calls, warmup=1, pause_s=0.0)
    plain, shifted = (timing.medians_ms()[0] for timing in time_steps([without, with_shifted], alternating))
    print(f"PFA-{args.backbone} ×{args.width:g} at {args.size}×{args.size}, {args.calls} alternating calls each:")
    print(f"  without shifted products {plain:8.1f} ms")
    print(f"  with shifted products    {shifted:8.1f} ms")
    print(f"  ratio {shifted / plain:.3f}   outputs differ by {difference:.1e} (relative)")
    print(f"machine: {machine.summary(machine.describe())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
