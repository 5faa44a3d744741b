"""glibc's allocator settings for a process that develops one large raw after another: freed memory stays in the
heap for the next unit instead of going back to the kernel and being faulted in again.

A unit allocates and frees the same few large buffers (LibRaw's 16-bit working image, ~240 MB for a Canon raw;
the developed image; the encoded shards). With glibc's defaults every buffer above 32 MiB is mmapped and unmapped
on free, and each thread other than the main one gets an arena of its own that cannot hold such a buffer: so
every unit pays the kernel to fault those pages in, zeroed, again. One arena, no mmaps and a trim threshold above
a unit's needs avoid that; the price is a resident set that stays near its peak between units.

``SETTINGS`` is the environment form, for processes started by us (the Dask workers: ``flows._env.WORKER_ENV``),
which glibc reads when the process starts. ``keep_freed_memory()`` applies the same settings to the running
process through ``mallopt``, for a run in the command line's own process (``piv3etl ingest --serial``).
"""

from __future__ import annotations

import ctypes
import os
import platform

SETTINGS = {
    "MALLOC_ARENA_MAX": "1",
    "MALLOC_MMAP_MAX_": "0",
    "MALLOC_TRIM_THRESHOLD_": str(1 << 30),
}

# glibc's mallopt parameter numbers (malloc.h) for the variables above.
_MALLOPT_PARAM = {"MALLOC_ARENA_MAX": -8, "MALLOC_MMAP_MAX_": -4, "MALLOC_TRIM_THRESHOLD_": -1}


def keep_freed_memory() -> list[str]:
    """Apply ``SETTINGS`` to this process's allocator, each unless the environment sets it (glibc read the user's
    value at start-up, and it wins). Returns the names applied: none off glibc (musl, macOS), where the defaults
    stay. Threads that allocated before the call keep their arenas; call it before a run starts its threads."""
    if platform.libc_ver()[0] != "glibc":
        return []
    mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    applied = []
    for name, value in SETTINGS.items():
        if name not in os.environ and mallopt(_MALLOPT_PARAM[name], int(value)) == 1:
            applied.append(name)
    return applied
