"""Keep freed memory in the process: big arrays without a page fault per page each time.

A bake or a tile builds and drops many arrays of tens of megabytes (a 1920×1080 frame's camera
rays, hits and shading points). glibc's malloc gives every block above its mmap threshold (at most
32 MiB, by default raised only as far as the largest block freed so far) its own mapping and
returns it to the kernel when it is freed, so the next array of that size faults in every page
again. On a virtual machine a page fault is dear: a frame-sized tile spent about 7 of its 19 CPU
seconds in the kernel (docs/performance.md, "Freed memory kept in the process").

``keep_freed_memory()`` raises the mmap and trim thresholds with ``mallopt``, so such blocks come
from the heap and stay there for the next array. A one-shot command (bake, evaluate, render, study,
assemble, a farm task) calls it once at its start; the long-lived services do not, since their heap
would then hold the largest request's memory for good. It does nothing where the C library is not
glibc. Results do not depend on it: only where the memory comes from changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
M_MMAP_THRESHOLD = -3
KEEP_BYTES = 1 << 30  # blocks up to 1 GiB come from the heap; up to 1 GiB of free heap top is kept

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds to KEEP_BYTES, once per process.

    Returns True where both were set, False where the C library has no ``mallopt`` (not glibc) or
    refused them.
    """
    global _done
    if _done is not None:
        return _done
    _done = False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, KEEP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, KEEP_BYTES))
    return _done
