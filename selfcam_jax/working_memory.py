"""XLA:CPU's working memory, kept from one call to the next.

XLA:CPU allocates a compiled program's temporaries afresh on every call and
frees them after it. glibc's malloc maps a block over its mmap threshold
(which rises as a process frees mapped blocks, to 32 MiB at most) straight
from the kernel and unmaps it on free, so each call faults every page of a
larger working memory in again, and the kernel zeroes each one first. The
PFA-ResNet-50 saliency net's 40 MB made 10 005 page faults per frame, and
without them the saliency + ResNet-101 step took 0.86–0.97 of its time on a
2-core AMD EPYC (``python -m bench.working_memory``). ``keep_freed_memory``
has glibc serve every block from its heap and keep what is freed there for
the next call: what a caching allocator does, at the cost that the process
holds on to its peak memory.

Only glibc (Linux) is changed. Other C libraries keep their own rules, and
the call says it changed nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
from functools import cache

# mallopt's parameter numbers (glibc's malloc.h).
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
# No block mapped from the kernel, every one from the heap; and the heap
# never trimmed (mallopt takes an int).
KEEP = ((M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, 2**31 - 1))


@cache
def _glibc() -> ctypes.CDLL | None:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")


def keep_freed_memory() -> bool:
    """Keep freed memory in the heap for the next call (module docstring).
    Returns whether the rules are set: False where the C library is not
    glibc. Calling it again changes nothing more."""
    libc = _glibc()
    if libc is None:
        return False
    for parameter, value in KEEP:
        if libc.mallopt(parameter, value) != 1:
            raise OSError(f"glibc's mallopt refused parameter {parameter} = {value}")
    return True
