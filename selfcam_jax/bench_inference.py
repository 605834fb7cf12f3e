"""Inference benchmark (``selfcam bench inference``): per-frame latency,
batch 1, warm, of the JAX networks against the same architecture and the same
weights in PyTorch on the CPU, measured in one run.

It ships in the package, unlike the harnesses in ``bench/``, because users run
the command on their own CPU to see what a policy step costs there; its
PyTorch side needs the optional ``bench`` extra (torch).

Each row times the whole step a policy runs on a BGR frame: preprocessing,
(saliency net, sigmoid, 1 % threshold, concatenation), frame-to-action net and
its six heads. The JAX side is timed twice: as a policy runs it, BatchNorm
folded into the convolutions (``selfcam_jax.fold``) and, on a CPU, the
convolutions computed as matrix products (``nets.matmul_conv``; the 3×3
stride-1 ones by Winograd's F(2×2, 3×3), ``nets.winograd``), and unfolded, as
trained. The three are timed in alternating blocks with a pause between (so
neither framework's spinning worker threads steal the other's cores), and the
medians over all timed frames are compared. Before timing, each JAX route's
outputs are compared with PyTorch's, so the row is known to time the same
computation. As a policy does, the benchmark first has glibc keep freed
memory for the next call (``selfcam_jax.working_memory``); that holds for
the whole process, PyTorch's side included.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfcam_jax import machine
from selfcam_jax.fold import fold_model
from selfcam_jax.nets import (
    SaliencyAugmentedNet,
    build_frame_to_action,
    build_saliency,
    inference_compiler_options,
    inference_matmul_convs,
    init_variables,
    keep_inference_memory,
)
from selfcam_jax.pretrained import export_state_dict


@dataclass(frozen=True)
class BenchModel:
    name: str  # the row's label
    arch: str  # frame-to-action architecture
    saliency: str | None = None  # saliency backbone, None for an RGB-only net


MODELS = {
    model.name: model
    for model in (
        BenchModel("saliency+resnet101", "resnet101", "resnet50"),
        BenchModel("resnet101", "resnet101"),
        BenchModel("resnet50", "resnet50"),
        BenchModel("mobilenet_v2", "mobilenet_v2"),
    )
}


@dataclass(frozen=True)
class BenchSettings:
    size: int = 224  # input height and width (thesis 4.1)
    width: float = 1.0  # width multiplier of every network (1 = the real thing)
    frames: int = 10  # timed frames per framework per round
    rounds: int = 3  # alternating JAX / PyTorch rounds
    warmup: int = 3  # untimed frames per framework before timing
    pause_s: float = 0.2  # idle time between blocks
    ynn: bool = True  # XLA:CPU convolutions through YNNPACK (nets.inference_compiler_options)
    matmul_convs: bool = True  # folded nets' convolutions as matrix products (nets.inference_matmul_convs)
    keep_memory: bool = True  # freed memory kept for the next call, as a policy does (selfcam_jax.working_memory)


Step = Callable[[], dict[str, np.ndarray]]


@dataclass(frozen=True)
class Contenders:
    """One row's implementations, each a no-argument call that runs one frame
    to completion and returns the head outputs as NumPy arrays: JAX with
    BatchNorm folded (what a policy runs), JAX unfolded, PyTorch."""

    jax_step: Step
    jax_unfolded_step: Step
    torch_step: Step
    params: int
    flops: float
    compiler_options: dict[str, str | bool]
    matmul_convs: bool  # the folded nets compute their convolutions as matrix products
    memory_kept: bool  # glibc keeps freed memory for the next call (selfcam_jax.working_memory)


def _random_frame(size: int) -> np.ndarray:
    """A BGR frame (1, size, size, 3), pixels 0..255, as float32."""
    return np.random.default_rng(0).integers(0, 256, (1, size, size, 3)).astype(np.float32)


def _flax_models(model: BenchModel, settings: BenchSettings) -> tuple[SaliencyAugmentedNet, dict[str, Any]]:
    """The Flax nets of a row and their (random) variables."""
    in_channels = 3 if model.saliency is None else 4
    net = build_frame_to_action(model.arch, in_channels, width=settings.width)
    variables = {"network": init_variables(net, jax.random.key(0), in_channels, settings.size)}
    saliency = None
    if model.saliency is not None:
        saliency = build_saliency(model.saliency, settings.width)
        variables["saliency"] = init_variables(saliency, jax.random.key(1), 3, settings.size)
    return SaliencyAugmentedNet(net, saliency), variables


def _torch_twin(model: BenchModel, settings: BenchSettings, augmented: SaliencyAugmentedNet, variables: dict[str, Any]):
    """The PyTorch twin of ``augmented``, given the very same weights."""
    import torch

    from selfcam_jax.nets import torch_reference as reference

    sizes, width = dict(augmented.network.head_sizes), settings.width
    network: torch.nn.Module
    if model.arch == "mobilenet_v2":
        network = reference.MobileNetV2(augmented.in_channels, sizes, width=width)
    else:
        network = reference.ResNet(model.arch, augmented.in_channels, sizes, width=width)
    reference.load_exported(network, export_state_dict(augmented.network, variables["network"]))
    saliency = None
    if model.saliency is not None and augmented.saliency is not None:
        saliency = reference.PFA(model.saliency, width)
        reference.load_exported(saliency, export_state_dict(augmented.saliency, variables["saliency"]))
    twin = reference.SaliencyAugmented(network, saliency).eval()
    return twin.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # torch's stubs omit it


def _jax_step(model: SaliencyAugmentedNet, variables: dict[str, Any], frame: jax.Array, options: dict) -> Step:
    apply = jax.jit(model.apply).lower(variables, frame).compile(options or None)

    def step() -> dict[str, np.ndarray]:
        outputs, _ = apply(variables, frame)
        return {name: np.asarray(value) for name, value in jax.block_until_ready(outputs).items()}

    return step


def _compiler_options(settings: BenchSettings) -> dict[str, str | bool]:
    return {**inference_compiler_options()} if settings.ynn else {}


def _folded(
    augmented: SaliencyAugmentedNet, variables: dict[str, Any], settings: BenchSettings
) -> tuple[SaliencyAugmentedNet, dict[str, Any], bool]:
    """The row's nets as a policy runs them: BatchNorm folded, and on a CPU
    convolutions as matrix products. The last item: whether they are."""
    matmul_convs = settings.matmul_convs and inference_matmul_convs()
    folded, folded_variables = fold_model(augmented, variables, matmul_convs)
    return folded, folded_variables, matmul_convs


def policy_step(model: BenchModel, settings: BenchSettings) -> Step:
    """The row's JAX step alone, as a policy runs it (no PyTorch twin)."""
    folded, folded_variables, _ = _folded(*_flax_models(model, settings), settings)
    return _jax_step(folded, folded_variables, jnp.asarray(_random_frame(settings.size)), _compiler_options(settings))


def build_contenders(model: BenchModel, settings: BenchSettings) -> Contenders:
    """Every side of a row, each ready to run one frame."""
    import torch

    memory_kept = settings.keep_memory and keep_inference_memory()  # as the learned policy
    augmented, variables = _flax_models(model, settings)
    twin = _torch_twin(model, settings, augmented, variables)
    folded, folded_variables, matmul_convs = _folded(augmented, variables, settings)
    frame = _random_frame(settings.size)
    jax_frame = jnp.asarray(frame)
    options = _compiler_options(settings)
    lowered = jax.jit(folded.apply).lower(folded_variables, jax_frame)
    flops = float((lowered.cost_analysis() or {}).get("flops", float("nan")))
    torch_frame = torch.from_numpy(frame.transpose(0, 3, 1, 2).copy()).contiguous(memory_format=torch.channels_last)

    def torch_step() -> dict[str, np.ndarray]:
        with torch.inference_mode():
            outputs, _ = twin(torch_frame)
        return {name: value.numpy() for name, value in outputs.items()}

    params = sum(
        int(np.prod(leaf.shape)) for leaf in jax.tree.leaves({name: v["params"] for name, v in variables.items()})
    )
    return Contenders(
        _jax_step(folded, folded_variables, jax_frame, options),
        _jax_step(augmented, variables, jax_frame, options),
        torch_step,
        params,
        flops,
        options,
        matmul_convs,
        memory_kept,
    )


@dataclass
class Timings:
    """Per-frame wall-clock and process CPU seconds (all threads) of one side.
    On a shared machine the CPU time is the steadier figure: it does not
    count the time other processes hold the cores."""

    wall: list[float]
    cpu: list[float]

    def medians_ms(self) -> tuple[float, float]:
        return float(np.median(self.wall) * 1e3), float(np.median(self.cpu) * 1e3)


def _time_block(step: Callable[[], Any], frames: int, into: Timings) -> None:
    for _ in range(frames):
        wall, cpu = time.perf_counter(), time.process_time()
        step()
        into.wall.append(time.perf_counter() - wall)
        into.cpu.append(time.process_time() - cpu)


def time_steps(steps: list[Step], settings: BenchSettings) -> list[Timings]:
    """Timings of each step over alternating blocks, after a warm-up."""
    for step in steps:
        _time_block(step, settings.warmup, Timings([], []))
    timings = [Timings([], []) for _ in steps]
    for _ in range(settings.rounds):
        for step, into in zip(steps, timings):
            time.sleep(settings.pause_s)
            _time_block(step, settings.frames, into)
    return timings


def output_difference(jax_step: Step, torch_step: Step) -> tuple[float, float]:
    """Max abs difference of the two sides' head outputs, and that relative to
    the largest output (random deep nets give logits in the thousands)."""
    jax_out, torch_out = jax_step(), torch_step()
    difference = max(float(np.abs(jax_out[name] - torch_out[name]).max()) for name in jax_out)
    scale = max(float(np.abs(value).max()) for value in torch_out.values())
    return difference, difference / max(scale, 1e-12)


def benchmark_model(model: BenchModel, settings: BenchSettings) -> dict[str, Any]:
    contenders = build_contenders(model, settings)
    difference, relative = output_difference(contenders.jax_step, contenders.torch_step)
    unfolded_difference, unfolded_relative = output_difference(contenders.jax_unfolded_step, contenders.torch_step)
    timings = time_steps([contenders.jax_step, contenders.jax_unfolded_step, contenders.torch_step], settings)
    (jax_ms, jax_cpu_ms), (unfolded_ms, unfolded_cpu_ms), (torch_ms, torch_cpu_ms) = (t.medians_ms() for t in timings)
    return {
        "model": model.name,
        "jax_ms": round(jax_ms, 2),
        "torch_ms": round(torch_ms, 2),
        "ratio": round(jax_ms / torch_ms, 3),
        "jax_unfolded_ms": round(unfolded_ms, 2),
        "unfolded_ratio": round(unfolded_ms / torch_ms, 3),
        "params": contenders.params,
        "gflops": round(contenders.flops / 1e9, 3),
        "jax_cpu_ms": round(jax_cpu_ms, 2),
        "jax_unfolded_cpu_ms": round(unfolded_cpu_ms, 2),
        "torch_cpu_ms": round(torch_cpu_ms, 2),
        "cpu_ratio": round(jax_cpu_ms / torch_cpu_ms, 3),
        "max_abs_diff": difference,
        "max_rel_diff": relative,
        "unfolded_max_abs_diff": unfolded_difference,
        "unfolded_max_rel_diff": unfolded_relative,
        "size": settings.size,
        "width": settings.width,
        "frames_timed": settings.frames * settings.rounds,
        "xla_options": contenders.compiler_options,
        "matmul_convs": contenders.matmul_convs,
        "freed_memory_kept": contenders.memory_kept,
        "machine": machine.describe(with_torch=True),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    header = (
        f"{'model':<20} {'JAX ms':>8} {'PyTorch ms':>10} {'ratio':>6} {'CPU ratio':>9} "
        f"{'unfolded ms':>11} {'ratio':>6} {'params':>11} {'GFLOPs':>7}"
    )
    lines = [header, "-" * len(header)]
    for row in rows:
        lines.append(
            f"{row['model']:<20} {row['jax_ms']:>8.1f} {row['torch_ms']:>10.1f} "
            f"{row['ratio']:>6.2f} {row['cpu_ratio']:>9.2f} {row['jax_unfolded_ms']:>11.1f} "
            f"{row['unfolded_ratio']:>6.2f} {row['params']:>11,} {row['gflops']:>7.2f}"
        )
    loads = ", ".join(f"{row['load_avg_1min']:.1f}" for row in rows)
    lines.append(
        "(medians per frame; JAX: BatchNorm folded into the convs, as a policy runs; unfolded: as trained;"
        f" ratio = JAX / PyTorch; load average during the rows: {loads})"
    )
    if rows and not rows[0]["freed_memory_kept"]:
        lines.append("(glibc's malloc left as it is: freed blocks over 32 MiB go back to the kernel)")
    if rows:
        lines.append(f"machine: {machine.summary(rows[0]['machine'])}")
    return "\n".join(lines)
