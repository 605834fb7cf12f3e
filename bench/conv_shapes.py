"""Where XLA:CPU loses to PyTorch, one convolution at a time: each
convolution shape of a ResNet-50 at batch 1 on a 224×224 frame (or, with
``--net pfa-decoder``, of the PFA saliency decoder on a ResNet-50's taps),
computed as XLA's convolution (through YNNPACK, as
``nets.inference_compiler_options`` asks), by the inference nets' route on a
CPU ("product": a 3×3 stride-1 one by Winograd's F(2×2, 3×3) from a kernel
transformed once, ``nets.winograd``; any other as a matrix product,
``nets.matmul_conv``: gathered, or shifted products past the gathering limit,
or XLA's where neither pays), and by PyTorch's oneDNN, each followed by its
bias and ReLU.

    .venv/bin/python -m bench.conv_shapes             # needs the bench extra (torch)
    .venv/bin/python -m bench.conv_shapes --net pfa-decoder
    .venv/bin/python -m bench.conv_shapes --json out.json

For each shape it prints the milliseconds per convolution and how many cores
each route kept busy (CPU time over wall time): on the 2-core AMD EPYC of
this project XLA's convolution on 56×56 maps runs on one core, where the
product and oneDNN use both. Each convolution runs ``REPEATS`` times in one
compiled call (on its own output where the shape allows, else on fresh
inputs), so the per-call dispatch does not count; the ratios are against
PyTorch measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

from rig.files import atomic_write_text
from selfcam_jax import machine
from selfcam_jax.nets import inference_compiler_options, keep_inference_memory
from selfcam_jax.nets.layers import torch_padding
from selfcam_jax.nets.matmul_conv import FLAX_2D, Padding, conv_as_matmul
from selfcam_jax.nets.winograd import takes_winograd, winograd_conv, winograd_kernel

REPEATS = 6


@dataclass(frozen=True)
class Shape:
    name: str
    size: int  # input height and width
    channels: int
    features: int
    kernel: int | tuple[int, int]  # side, or (height, width)
    stride: int
    count: int  # how many the net holds
    dilation: int = 1

    @property
    def chains(self) -> bool:
        """Its output has its input's shape, so it can run on its own output, as in a net."""
        return self.stride == 1 and self.channels == self.features

    @property
    def kernel_hw(self) -> tuple[int, int]:
        return (self.kernel, self.kernel) if isinstance(self.kernel, int) else self.kernel


# torchvision's ResNet-50 (the stride on the 3×3 convolution of a bottleneck)
RESNET50 = [
    Shape("stem 7×7/2", 224, 3, 64, 7, 2, 1),
    Shape("layer1 1×1 64→64", 56, 64, 64, 1, 1, 1),
    Shape("layer1 3×3 64", 56, 64, 64, 3, 1, 3),
    Shape("layer1 1×1 64→256", 56, 64, 256, 1, 1, 4),
    Shape("layer1 1×1 256→64", 56, 256, 64, 1, 1, 2),
    Shape("layer2 3×3/2 128", 56, 128, 128, 3, 2, 1),
    Shape("layer2 3×3 128", 28, 128, 128, 3, 1, 3),
    Shape("layer2 1×1 128→512", 28, 128, 512, 1, 1, 4),
    Shape("layer2 1×1 512→128", 28, 512, 128, 1, 1, 3),
    Shape("layer3 3×3/2 256", 28, 256, 256, 3, 2, 1),
    Shape("layer3 3×3 256", 14, 256, 256, 3, 1, 5),
    Shape("layer3 1×1 256→1024", 14, 256, 1024, 1, 1, 6),
    Shape("layer3 1×1 1024→256", 14, 1024, 256, 1, 1, 5),
    Shape("layer4 3×3/2 512", 14, 512, 512, 3, 2, 1),
    Shape("layer4 3×3 512", 7, 512, 512, 3, 1, 2),
    Shape("layer4 1×1 512→2048", 7, 512, 2048, 1, 1, 3),
    Shape("layer4 1×1 2048→512", 7, 2048, 512, 1, 1, 2),
]

# The PFA decoder (nets/pfa.py) on a ResNet-50's taps of a 224×224 frame: C1
# 112×112×64, C2 56×56×256, C3 28×28×512 (C4 and C5's CPFEs are smaller).
PFA_DECODER = [
    Shape("c3 atrous 3×3 r3", 28, 512, 32, 3, 1, 1, dilation=3),
    Shape("c3 atrous 3×3 r5", 28, 512, 32, 3, 1, 1, dilation=5),
    Shape("c3 atrous 3×3 r7", 28, 512, 32, 3, 1, 1, dilation=7),
    Shape("c1 3×3 64", 112, 64, 64, 3, 1, 1),
    Shape("c2 3×3 256→64", 56, 256, 64, 3, 1, 1),
    Shape("c12 3×3 128→64", 112, 128, 64, 3, 1, 1),
    Shape("attention 1×9 64→32", 112, 64, 32, (1, 9), 1, 1),
    Shape("attention 9×1 64→32", 112, 64, 32, (9, 1), 1, 1),
    Shape("attention 9×1 32→1", 112, 32, 1, (9, 1), 1, 1),
    Shape("attention 1×9 32→1", 112, 32, 1, (1, 9), 1, 1),
]
NETS = {"resnet50": ("ResNet-50", RESNET50), "pfa-decoder": ("The PFA decoder", PFA_DECODER)}


@dataclass(frozen=True)
class Timing:
    ms: float  # wall time per convolution, median
    cores: float  # CPU time over wall time: the cores kept busy


def _time(call: Callable[[], object], frames: int) -> Timing:
    call()
    walls, cpus = [], []
    for _ in range(frames):
        wall, cpu = time.perf_counter(), time.process_time()
        call()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return Timing(float(np.median(walls)) * 1e3 / REPEATS, float(np.sum(cpus) / np.sum(walls)))


def _inputs(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(REPEATS, 1, shape.size, shape.size, shape.channels)).astype(np.float32)
    kh, kw = shape.kernel_hw
    fan_in = kh * kw * shape.channels
    w = (rng.normal(size=(kh, kw, shape.channels, shape.features)) / np.sqrt(fan_in)).astype(np.float32)
    return x, w, rng.normal(size=shape.features).astype(np.float32) * 0.1


def _winograd(v: jax.Array, w: jax.Array, strides: tuple[int, int], padding: Padding, **_: object) -> jax.Array:
    return winograd_conv(v, w, padding)


def _inference_route(shape: Shape) -> tuple[Callable, Callable[[np.ndarray], np.ndarray]]:
    """(convolution, kernel form) as the inference nets run this shape on a
    CPU: by Winograd's F(2×2, 3×3) from a kernel transformed once where that
    applies, else as a product."""
    if takes_winograd(shape.kernel_hw, shape.stride, shape.dilation, 1):
        return _winograd, winograd_kernel
    return conv_as_matmul, np.asarray


def _jax_route(
    shape: Shape, convolve: Callable, frames: int, kernel_form: Callable[[np.ndarray], np.ndarray] = np.asarray
) -> tuple[Timing, np.ndarray]:
    x, w, b = _inputs(shape)
    x, w, b = jnp.asarray(x), jnp.asarray(kernel_form(w)), jnp.asarray(b)
    strides, dilation = (shape.stride, shape.stride), (shape.dilation, shape.dilation)
    padding = torch_padding(shape.kernel_hw, shape.dilation)

    def layer(v: jax.Array) -> jax.Array:
        z = convolve(v, w, strides, padding, rhs_dilation=dilation, dimension_numbers=FLAX_2D)
        return jax.nn.relu(z + b)

    def repeated(x: jax.Array) -> list[jax.Array]:
        if shape.chains:
            v = x[0]
            for _ in range(REPEATS):
                v = layer(v)
            return [v]
        return [layer(x[index]) for index in range(REPEATS)]

    compiled = jax.jit(repeated).lower(x).compile(inference_compiler_options() or None)
    return _time(lambda: jax.block_until_ready(compiled(x)), frames), np.asarray(compiled(x)[-1])


def _torch_route(shape: Shape, frames: int) -> tuple[Timing, np.ndarray]:
    import torch

    x, w, b = _inputs(shape)
    padding = tuple(low for low, _ in torch_padding(shape.kernel_hw, shape.dilation))  # as the JAX side pads
    conv = torch.nn.Conv2d(
        shape.channels, shape.features, shape.kernel_hw, shape.stride, padding, dilation=shape.dilation
    )
    conv.weight.data = torch.from_numpy(w.transpose(3, 2, 0, 1).copy())
    conv.bias.data = torch.from_numpy(b)
    conv = conv.eval().to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    inputs = [torch.from_numpy(v.transpose(0, 3, 1, 2).copy()).contiguous(memory_format=torch.channels_last) for v in x]

    def repeated() -> torch.Tensor:
        with torch.inference_mode():
            if shape.chains:
                v = inputs[0]
                for _ in range(REPEATS):
                    v = torch.relu(conv(v))
                return v
            return [torch.relu(conv(v)) for v in inputs][-1]

    return _time(repeated, frames), repeated().numpy().transpose(0, 2, 3, 1)


def measure(shape: Shape, frames: int) -> dict:
    xla, xla_out = _jax_route(shape, jax.lax.conv_general_dilated, frames)
    convolve, kernel_form = _inference_route(shape)
    product, product_out = _jax_route(shape, convolve, frames, kernel_form)
    torch_timing, torch_out = _torch_route(shape, frames)
    scale = float(np.abs(torch_out).max())
    difference = max(float(np.abs(out - torch_out).max()) for out in (xla_out, product_out)) / scale
    return {
        **asdict(shape),
        "xla": asdict(xla),
        "product": asdict(product),
        "torch": asdict(torch_timing),
        "xla_ratio": round(xla.ms / torch_timing.ms, 3),
        "product_ratio": round(product.ms / torch_timing.ms, 3),
        "max_rel_diff": difference,
    }


def format_table(rows: list[dict], described: dict, net: str = "ResNet-50") -> str:
    """``described``: the machine, as ``machine.describe`` gives it; ``net``: whose convolutions the rows are."""
    header = (
        f"{'convolution':<22} {'count':>5} {'XLA ms':>7} {'cores':>5} {'product ms':>10} {'cores':>5}"
        f" {'PyTorch ms':>10} {'cores':>5} {'XLA ratio':>9} {'product ratio':>13}"
    )
    lines = [header, "-" * len(header)]
    for row in rows:
        xla, product, torch_timing = row["xla"], row["product"], row["torch"]
        lines.append(
            f"{row['name']:<22} {row['count']:>5} {xla['ms']:>7.2f} {xla['cores']:>5.2f} {product['ms']:>10.2f}"
            f" {product['cores']:>5.2f} {torch_timing['ms']:>10.2f} {torch_timing['cores']:>5.2f}"
            f" {row['xla_ratio']:>9.2f} {row['product_ratio']:>13.2f}"
        )
    totals = {route: sum(row[route]["ms"] * row["count"] for row in rows) for route in ("xla", "product", "torch")}
    lines.append(
        f"{net}'s convolutions in all (ms, each shape × its count): XLA {totals['xla']:.1f},"
        f" product {totals['product']:.1f}, PyTorch {totals['torch']:.1f}"
    )
    lines.append(f"machine: {machine.summary(described)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20, help="timed calls per route and shape (default 20)")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON to FILE")
    parser.add_argument(
        "--net", choices=tuple(NETS), default="resnet50", help="whose convolution shapes to time (default resnet50)"
    )
    args = parser.parse_args(argv)
    if args.frames < 1:
        print(f"bench.conv_shapes: --frames must be at least 1, got {args.frames}", file=sys.stderr)
        return 2
    # as selfcam bench inference: PyTorch's OpenMP workers sleep while they wait
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        import torch
    except ImportError:
        print("bench.conv_shapes needs PyTorch: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    torch.set_num_threads(machine.usable_cores())
    keep_inference_memory()  # as a policy runs, for every route
    net, shapes = NETS[args.net]
    rows = []
    for shape in shapes:
        rows.append(measure(shape, args.frames))
        print(f"  {shape.name}: done", file=sys.stderr, flush=True)
    described = machine.describe(with_torch=True)
    print(format_table(rows, described, net))
    if args.json:
        atomic_write_text(args.json, json.dumps({"machine": described, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
