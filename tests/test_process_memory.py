"""pointsss.process_memory: a one-shot process keeps freed memory, so a big array allocated again
comes from the heap instead of a fresh mapping; the services' processes are left as they are."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pointsss.process_memory import keep_freed_memory

# allocate a 64 MiB array, free it, allocate it again: where does glibc put the second one? mallinfo2's
# hblks counts the blocks that have a mapping of their own (each freed block goes back to the kernel,
# and the next one is faulted in and zeroed afresh); arena is the heap's size
PROBE = """
import ctypes, sys
import numpy as np
if sys.argv[1] == "keep":
    from pointsss.process_memory import keep_freed_memory
    assert keep_freed_memory()
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
a = np.ones(8 << 20); del a
a = np.ones(8 << 20)
info = libc.mallinfo2()
print(info.hblks, info.arena)
"""

BLOCK = 64 << 20


def _where(mode: str) -> tuple[int, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    hblks, arena = out.stdout.split()[-2:]
    return int(hblks), int(arena)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_big_arrays_are_reused_from_the_heap():
    plain, kept = _where("plain"), _where("keep")
    # glibc's default: a block above 32 MiB always gets its own mapping, outside the heap
    assert plain[1] < BLOCK, plain
    # kept: it comes from the heap, which keeps it for the next array after it is freed (the blocks
    # mapped before, while numpy was imported, stay as they were)
    assert kept[1] >= BLOCK and kept[0] < plain[0], (kept, plain)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_keep_freed_memory_is_set_once_and_says_so():
    assert keep_freed_memory() is True
    assert keep_freed_memory() is True  # the second call changes nothing and answers the same


def test_one_shot_commands_keep_memory_and_the_services_do_not():
    from cli.main import COMMANDS, ONE_SHOT_COMMANDS

    assert ONE_SHOT_COMMANDS <= set(COMMANDS)
    assert {"bake", "evaluate", "render"} <= ONE_SHOT_COMMANDS
    assert "serve" not in ONE_SHOT_COMMANDS
