"""What machine a measurement ran on: the CPU model, its cores, the
instruction-set extensions that decide which kernels XLA and oneDNN pick, and
the library versions and thread settings. Every benchmark prints it beside its
numbers, because the same code runs at different ratios on different CPUs."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Any

# The extensions that change the convolution and matmul kernels on x86.
ISA_EXTENSIONS = (
    "fma",
    "avx2",
    "avx512f",
    "avx512bw",
    "avx512_vnni",
    "avx512_bf16",
    "avx_vnni",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
)
CPUINFO = Path("/proc/cpuinfo")


def _cpuinfo_field(name: str) -> str:
    if not CPUINFO.exists():
        return ""
    for line in CPUINFO.read_text(errors="replace").splitlines():
        key, _, value = line.partition(":")
        if key.strip() == name:
            return value.strip()
    return ""


def cpu_model() -> str:
    """The CPU's marketing name (Linux /proc/cpuinfo, macOS sysctl), else what platform knows."""
    name = _cpuinfo_field("model name")
    if not name and platform.system() == "Darwin":
        result = subprocess.run(["sysctl", "-n", "machdep.cpu.brand_string"], capture_output=True, text=True)
        name = result.stdout.strip()
    return name or platform.processor() or platform.machine()


def isa_extensions() -> list[str]:
    """Which of ISA_EXTENSIONS the CPU reports (x86 Linux; empty elsewhere)."""
    flags = set(_cpuinfo_field("flags").split())
    return [extension for extension in ISA_EXTENSIONS if extension in flags]


def usable_cores() -> int:
    """Cores this process may run on (a container or taskset may allow fewer than the machine has)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS has no affinity call
        return os.cpu_count() or 1


def describe(with_torch: bool = False) -> dict[str, Any]:
    import jax
    import jaxlib

    info: dict[str, Any] = {
        "cpu": cpu_model(),
        "architecture": platform.machine(),
        "cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "isa": isa_extensions(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "jax_backend": jax.default_backend(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS", ""),
    }
    if with_torch:
        import torch

        info.update(
            torch=torch.__version__,
            torch_threads=torch.get_num_threads(),
            torch_onednn=bool(torch.backends.mkldnn.is_available()),
            omp_wait_policy=os.environ.get("OMP_WAIT_POLICY", "default"),
        )
    return info


def summary(info: dict[str, Any]) -> str:
    """One line: 'AMD EPYC, 2 cores (fma, avx2), JAX 0.10.2 on cpu, PyTorch 2.13.0 (2 threads, oneDNN)'."""
    isa = ", ".join(info["isa"]) or "no AVX2/AVX-512/AMX reported"
    cores = (
        f"{info['usable_cores']} of {info['cores']} cores"
        if info["usable_cores"] != info["cores"]
        else f"{info['cores']} cores"
    )
    line = f"{info['cpu']} ({info['architecture']}), {cores} ({isa}), JAX {info['jax']} on {info['jax_backend']}"
    if "torch" in info:
        onednn = ", oneDNN" if info["torch_onednn"] else ""
        line += f", PyTorch {info['torch']} ({info['torch_threads']} threads{onednn})"
    return line
