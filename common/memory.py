"""Keep freed memory in the process instead of handing it back to the system at every free.

glibc's malloc serves a block above its mmap threshold (128 KiB at first, rising to at most 32 MiB) with a fresh
mapping and unmaps it on free, and trims the heap's top above 128 KiB. A batch's tensors are such blocks: every
training step, every forward pass of pd-mine, touched its pages anew, and the kernel's page faults took a third of
pd-mine's time and a third of a tiny-driver training step on the project's 2-core machine (docs/performance.md,
"Page faults in the torch processes"). With both thresholds at 1 GiB, freed blocks stay in the heap and the next
step reuses them: the memory is only not given back between steps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

KEEP_BYTES = 1 << 30
# The environment names glibc reads at a process's start (for spawned children) -> mallopt's parameter (malloc.h).
_PARAMETERS = {"MALLOC_TRIM_THRESHOLD_": -1, "MALLOC_MMAP_THRESHOLD_": -3}

_applied: list[bool] = []


def keep_freed_memory() -> bool:
    """Raise glibc's trim and mmap thresholds in this process and in the processes it spawns from now on. True
    when this process's malloc took them; False where there is no glibc (macOS, musl): only a speed-up is lost."""
    if _applied:
        return _applied[0]
    mallopt = _mallopt()
    ok = mallopt is not None
    for name, parameter in _PARAMETERS.items():
        if name in os.environ:
            continue  # a user's own setting, which glibc read when this process started
        os.environ[name] = str(KEEP_BYTES)
        if mallopt is not None:
            ok = mallopt(parameter, KEEP_BYTES) == 1 and ok
    _applied.append(ok)
    return ok


def _mallopt():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
    except OSError:
        return None
    fn = getattr(libc, "mallopt", None)
    if fn is not None:
        fn.argtypes, fn.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return fn
