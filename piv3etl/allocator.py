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

Reused memory is not zeroed, and a decoder that leaves part of a buffer unwritten then hands on whatever an earlier
unit left there. ``zero_filled_allocations()`` closes that hole where it was seen: around the opening of a raw.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

SETTINGS = {
    "MALLOC_ARENA_MAX": "1",
    "MALLOC_MMAP_MAX_": "0",
    "MALLOC_TRIM_THRESHOLD_": str(1 << 30),
}

# glibc's mallopt parameter numbers (malloc.h) for the variables above, and M_PERTURB's.
_MALLOPT_PARAM = {"MALLOC_ARENA_MAX": -8, "MALLOC_MMAP_MAX_": -4, "MALLOC_TRIM_THRESHOLD_": -1}
_M_PERTURB = -6


@functools.cache
def _mallopt() -> Callable[[int, int], int] | None:
    if platform.libc_ver()[0] != "glibc":
        return None
    mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return mallopt


def keep_freed_memory() -> list[str]:
    """Apply ``SETTINGS`` to this process's allocator, each unless the environment sets it (glibc read the user's
    value at start-up, and it wins). Returns the names applied: none off glibc (musl, macOS), where the defaults
    stay. Threads that allocated before the call keep their arenas; call it before a run starts its threads."""
    mallopt = _mallopt()
    if mallopt is None:
        return []
    applied = []
    for name, value in SETTINGS.items():
        if name not in os.environ and mallopt(_MALLOPT_PARAM[name], int(value)) == 1:
            applied.append(name)
    return applied


_zero_fill_lock = threading.Lock()
_zero_fill_depth = 0


@contextmanager
def zero_filled_allocations() -> Iterator[None]:
    """Within the block, memory that malloc hands out is zeroed, as a fresh mmap would be (glibc only).

    Why: a damaged raw can declare a larger image than it holds, and LibRaw then leaves part of its raw buffer
    unwritten. With glibc's defaults that buffer is a fresh mmap, all zeroes. Under ``SETTINGS`` it is heap memory
    freed by an earlier unit, so the stored mosaic and developed image would carry bytes of another file, and differ
    from run to run. glibc's M_PERTURB fills each new allocation with the complement of a byte (0xFF: zeroes) and
    each freed one with that byte. It is process-wide, so other threads' allocations in the block are zeroed too:
    harmless, and cheap for the short window of opening a raw (in bench/raw_ingest.py's "LibRaw open + unpack"
    stage). Blocks may nest and overlap across threads; the last to leave restores the user's ``MALLOC_PERTURB_``
    (or none)."""
    global _zero_fill_depth
    mallopt = _mallopt()
    if mallopt is None:
        yield
        return
    with _zero_fill_lock:
        if _zero_fill_depth == 0:
            mallopt(_M_PERTURB, 0xFF)
        _zero_fill_depth += 1
    try:
        yield
    finally:
        with _zero_fill_lock:
            _zero_fill_depth -= 1
            if _zero_fill_depth == 0:
                mallopt(_M_PERTURB, _users_perturb_byte())


def _users_perturb_byte() -> int:
    """glibc reads ``MALLOC_PERTURB_`` as a number in C's notation (42, 0x2a, 052); anything else means none."""
    value = os.environ.get("MALLOC_PERTURB_", "0").strip()
    octal = len(value) > 1 and value[0] == "0" and value[1] not in "xX"
    try:
        return int(value, 8 if octal else 0) & 0xFF
    except ValueError:
        return 0
