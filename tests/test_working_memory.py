"""Freed memory kept for the next call (selfcam_jax.working_memory): a large
block freed and taken again faults its pages in again under glibc's own rules,
and not once kept. Each case runs in a fresh process, as malloc's rules hold
for a whole process."""

from __future__ import annotations

import platform
import subprocess
import sys
import textwrap

import pytest

from selfcam_jax import working_memory

MIB = 2**20

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="the rules are glibc's (Linux)"
)

# Page faults of a 48 MiB block (over glibc's 32 MiB mapping ceiling), written,
# freed, then taken and written again; the first line says whether keep applied.
SECOND_USE_FAULTS = textwrap.dedent(
    """
    import ctypes, resource, sys
    libc = ctypes.CDLL(None)
    libc.prctl(41, 1, 0, 0, 0)  # PR_SET_THP_DISABLE: no huge pages, so a fault is one 4 KiB page
    from selfcam_jax.policy import load_policy
    from selfcam_jax.working_memory import keep_freed_memory
    if sys.argv[1] == "policy":
        print(type(load_policy()).__name__ == "LearnedPolicy")  # the shipped model, built on the CPU
    else:
        print(keep_freed_memory() if sys.argv[1] == "keep" else False)
    libc.malloc.restype = ctypes.c_void_p
    size = 48 * 2**20
    def fill():
        block = libc.malloc(ctypes.c_size_t(size))
        ctypes.memset(block, 1, size)
        return block
    libc.free(ctypes.c_void_p(fill()))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    fill()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
)


def second_use_faults(mode: str) -> tuple[bool, int]:
    result = subprocess.run(
        [sys.executable, "-c", SECOND_USE_FAULTS, mode], capture_output=True, text=True, check=True, timeout=60
    )
    applied, faults = result.stdout.split()
    return applied == "True", int(faults)


@glibc_only
def test_a_freed_block_is_faulted_in_again_as_glibc_is_and_not_once_kept():
    applied, as_is = second_use_faults("as-is")
    assert not applied and as_is > 48 * MIB // 4096 // 2  # most of its 4 KiB pages again
    applied, kept = second_use_faults("keep")
    assert applied and kept < as_is // 20


@glibc_only
def test_the_learned_policy_keeps_freed_memory():
    _, as_is = second_use_faults("as-is")
    built, after_policy = second_use_faults("policy")
    assert built and after_policy < as_is // 20


def test_a_refused_rule_is_named(monkeypatch):
    class RefusingLibc:  # glibc refuses what it cannot set by returning 0
        def mallopt(self, parameter: int, value: int) -> int:
            return 0

    monkeypatch.setattr(working_memory, "_glibc", lambda: RefusingLibc())
    with pytest.raises(OSError, match=r"refused parameter -4 = 0"):
        working_memory.keep_freed_memory()


def test_other_c_libraries_are_left_as_they_are(monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("", ""))
    working_memory._glibc.cache_clear()
    try:
        assert working_memory.keep_freed_memory() is False
    finally:
        working_memory._glibc.cache_clear()
