"""`python -m bench.working_memory`: a row per model from two processes, one
keeping freed memory (timings are never checked: the benchmark measures them)."""

from __future__ import annotations

import platform

import pytest

from bench import working_memory


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the comparison is of glibc's rules")
def test_a_row_from_both_sides(capsys):
    argv = ["--models", "mobilenet_v2", "--rounds", "2", "--calls", "1", "--size", "32", "--width", "0.25"]
    assert working_memory.main(argv) == 0
    out = capsys.readouterr().out
    row = next(line.split() for line in out.splitlines() if line.startswith("mobilenet_v2"))
    as_is_ms, kept_ms, ratio, as_is_faults, kept_faults = map(float, row[1:])
    assert as_is_ms > 0 and kept_ms > 0
    # the ratio is of the unrounded times; the printed ones are rounded to 0.05 ms either way
    assert (kept_ms - 0.05) / (as_is_ms + 0.05) - 1e-3 <= ratio <= (kept_ms + 0.05) / max(as_is_ms - 0.05, 1e-3) + 1e-3
    assert as_is_faults >= 0 and kept_faults >= 0
    assert "machine: " in out


@pytest.mark.parametrize("argv", [["--rounds", "0"], ["--calls", "0"], ["--size", "16"], ["--width", "0"]])
def test_bad_options_exit_2(argv, capsys):
    assert working_memory.main(argv) == 2
    assert "bench.working_memory:" in capsys.readouterr().err
