"""keep_freed_memory: a batch-sized block comes from the heap and stays there when freed, instead of being mapped
afresh and unmapped at every free (whose page faults were a third of a training step, docs/performance.md)."""

import os
import subprocess
import sys

import pytest

# A child mallocs a 64 MiB block (above glibc's largest dynamic mmap threshold, 32 MiB), reads mallinfo2's
# mapped bytes while it lives and the heap's free bytes once it is freed.
CHILD = """
import ctypes, sys
if sys.argv[1] == "keep":
    from promptdrive.common.memory import keep_freed_memory
    assert keep_freed_memory()
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype, libc.malloc.restype = Info, ctypes.c_void_p
libc.malloc.argtypes, libc.free.argtypes = [ctypes.c_size_t], [ctypes.c_void_p]
block = libc.malloc(64 << 20)
mapped = libc.mallinfo2().hblkhd
libc.free(block)
print(mapped >= 64 << 20, libc.mallinfo2().fordblks >= 64 << 20)
"""


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}


def _block(mode: str) -> tuple[bool, bool]:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], env=_clean_env(), capture_output=True, text=True,
                         check=True)
    mapped, kept = out.stdout.split()
    return mapped == "True", kept == "True"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_a_large_block_comes_from_the_heap_and_stays_there_when_freed():
    assert _block("default") == (True, False)  # mapped for itself, handed back on free
    assert _block("keep") == (False, True)  # in the heap, and kept there for the next step


def test_spawned_children_inherit_the_setting_and_a_users_own_wins():
    env = _clean_env() | {"MALLOC_TRIM_THRESHOLD_": "12345"}
    code = ("import os; from promptdrive.common.memory import keep_freed_memory; keep_freed_memory(); "
            "print(os.environ['MALLOC_TRIM_THRESHOLD_'], os.environ['MALLOC_MMAP_THRESHOLD_'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["12345", str(1 << 30)]
