"""`selfcam bench inference`: the structure of its output on a tiny model
(timings are never checked: speed is measured by the benchmark itself)."""

from __future__ import annotations

import json
import platform
import sys

import pytest

from scheduler.cli import main
from selfcam_jax import bench_inference
from selfcam_jax.bench_inference import MODELS, BenchModel

TINY = ["--width", "0.0625", "--size", "32", "--frames", "1", "--rounds", "1"]


def test_default_rows_are_the_four_benchmarked_models():
    assert list(MODELS) == ["saliency+resnet101", "resnet101", "resnet50", "mobilenet_v2"]
    assert MODELS["saliency+resnet101"].saliency is not None
    assert all(MODELS[name].saliency is None for name in ("resnet101", "resnet50", "mobilenet_v2"))


def test_json_rows_on_a_tiny_saliency_model(monkeypatch, capsys):
    monkeypatch.setitem(MODELS, "tiny", BenchModel("tiny", "resnet18", saliency="resnet18"))
    monkeypatch.setattr(bench_inference.BenchSettings, "warmup", 1)
    assert main(["bench", "inference", "--json", "--models", "tiny", *TINY]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert isinstance(rows, list) and len(rows) == 1
    row = rows[0]
    assert {"model", "jax_ms", "torch_ms", "ratio", "params", "gflops", "jax_unfolded_ms", "unfolded_ratio"} <= set(row)
    assert row["model"] == "tiny" and row["size"] == 32
    assert row["jax_ms"] > 0 and row["torch_ms"] > 0 and row["jax_unfolded_ms"] > 0
    # Ratios are rounded to 3 decimals, the times to 2.
    assert row["ratio"] == pytest.approx(row["jax_ms"] / row["torch_ms"], rel=0.02, abs=1e-3)
    assert row["cpu_ratio"] == pytest.approx(row["jax_cpu_ms"] / row["torch_cpu_ms"], rel=0.02, abs=1e-3)
    assert row["unfolded_ratio"] == pytest.approx(row["jax_unfolded_ms"] / row["torch_ms"], rel=0.02, abs=1e-3)
    assert row["params"] > 0 and row["gflops"] > 0
    assert "xla_cpu_experimental_ynn_fusion_type" in row["xla_options"]
    assert row["matmul_convs"] is True  # on a CPU the policy's route computes convolutions as products
    if platform.libc_ver()[0] == "glibc":  # and keeps freed memory for the next call
        assert row["freed_memory_kept"] is True
    # All sides ran the same weights, folded or not: the outputs agree.
    assert row["max_rel_diff"] < 1e-4 and row["unfolded_max_rel_diff"] < 1e-4
    # The machine the numbers belong to.
    machine = row["machine"]
    assert machine["cpu"] and machine["cores"] >= 1 and isinstance(machine["isa"], list)
    assert machine["jax"] and machine["torch"] and machine["torch_threads"] >= 1


def test_xla_convs_times_the_folded_nets_with_xla_convolutions(monkeypatch, capsys):
    monkeypatch.setitem(MODELS, "tiny", BenchModel("tiny", "resnet18"))
    monkeypatch.setattr(bench_inference.BenchSettings, "warmup", 1)
    assert main(["bench", "inference", "--json", "--models", "tiny", "--xla-convs", *TINY]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    assert row["matmul_convs"] is False and row["max_rel_diff"] < 1e-4


def test_release_memory_leaves_malloc_as_it_is(monkeypatch, capsys):
    monkeypatch.setitem(MODELS, "tiny", BenchModel("tiny", "mobilenet_v2"))
    monkeypatch.setattr(bench_inference.BenchSettings, "warmup", 1)
    kept = []
    monkeypatch.setattr(bench_inference, "keep_inference_memory", lambda: kept.append(True) or True)
    assert main(["bench", "inference", "--models", "tiny", "--release-memory", *TINY]) == 0
    assert not kept
    assert "glibc's malloc left as it is" in capsys.readouterr().out


def test_the_table_names_its_machine():
    from selfcam_jax import machine

    info = machine.describe(with_torch=True)
    row = {
        "model": "m",
        "jax_ms": 1.0,
        "torch_ms": 2.0,
        "ratio": 0.5,
        "cpu_ratio": 0.5,
        "jax_unfolded_ms": 1.5,
        "unfolded_ratio": 0.75,
        "params": 1,
        "gflops": 0.1,
        "load_avg_1min": 0.5,
        "freed_memory_kept": True,
        "machine": info,
    }
    table = bench_inference.format_table([row])
    assert table.splitlines()[-1] == f"machine: {machine.summary(info)}"
    assert info["cpu"] in table and f"JAX {info['jax']}" in table and "PyTorch" in table
    assert table.splitlines()[2].split()[:7] == ["m", "1.0", "2.0", "0.50", "0.50", "1.5", "0.75"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--models", "resnet9000"], "--models = 'resnet9000': unknown model"),
        (["--size", "16"], "--size = 16"),
        (["--frames", "0"], "--frames = 0"),
    ],
)
def test_bad_options_exit_2(argv, message, capsys):
    assert main(["bench", "inference", *argv]) == 2
    assert message in capsys.readouterr().err


def test_without_torch_names_the_extra_and_exits_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    assert main(["bench", "inference", "--models", "mobilenet_v2"]) == 2
    assert "pip install -e '.[bench]'" in capsys.readouterr().err


def test_help_answers(capsys):
    with pytest.raises(SystemExit) as done:
        main(["bench", "inference", "--help"])
    assert done.value.code == 0
    assert "ratio" in capsys.readouterr().out
