"""Large objects written to a local disk with ``O_DIRECT``: from our buffer to the device, not through the page cache.

A buffered ``write()`` copies every byte into the page cache, and that copy is charged to the writing thread as
system time. ``python bench/store_writes.py`` writes the shards of the bench's 8 photos (53.7 MB per photo) both
ways in alternating rounds: 0.151-0.189 s of CPU per photo through zarr's ``LocalStore``, 0.005-0.007 s through
this store (2026-12-24). In ``bench/raw_ingest.py``'s stage table, the files and stored-object hashes of a photo
went from 0.129-0.180 s to 0.005 s. Nothing else changes: the same bytes under the same names, written to a
temporary name and renamed, as zarr's ``LocalStore`` does, and still fsynced before a group is committed. What the
page cache would have kept is read from the disk when read soon after; ``StoreConfig.direct_writes = False`` keeps
it there instead.

``O_DIRECT`` wants the memory, the file offset and the length aligned to the device's logical block. ``ALIGN``
(4 KiB) covers 512-byte and 4 KiB devices; ``aligned_join`` assembles a shard in such memory (the copy
``b"".join`` made anyway), and anything else is copied into it first. The tail past the last whole block is
written after switching the descriptor back to buffered IO. A file system that refuses ``O_DIRECT`` (tmpfs on
older kernels, some FUSE mounts) or a device with larger blocks gets the buffered write, the store does not try
again, and the process logs it once per file system. Objects under ``MIN_DIRECT_BYTES`` (metadata, small chunks)
are always buffered.
"""

from __future__ import annotations

import asyncio
import errno
import fcntl
import logging
import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from zarr.core.buffer import Buffer
from zarr.storage import LocalStore

ALIGN = 4096
MIN_DIRECT_BYTES = 1 << 20
_WRITE_STEP = 16 << 20  # bytes per write() call: a multiple of ALIGN
_O_DIRECT = getattr(os, "O_DIRECT", 0)  # Linux; elsewhere 0, and every write is buffered
HAS_O_DIRECT = bool(_O_DIRECT)
_CREATE = os.O_WRONLY | os.O_CREAT | os.O_TRUNC

log = logging.getLogger(__name__)
# File systems (by st_dev) whose refusal this process has reported: an operator wants to know once why a store's
# writes cost page-cache copies again, not once per group (each ArrayStore opens its own zarr store).
_REPORTED_DEVICES: set[int] = set()


def aligned_empty(nbytes: int) -> np.ndarray:
    """An uninitialised uint8 array of ``nbytes`` whose first byte is ``ALIGN``-aligned."""
    backing = np.empty(nbytes + ALIGN, dtype=np.uint8)
    start = -backing.ctypes.data % ALIGN
    return backing[start : start + nbytes]


def aligned_join(parts: Sequence[Any]) -> memoryview:
    """``b"".join(parts)`` into ``ALIGN``-aligned memory, so that ``DirectLocalStore`` writes it without a copy."""
    views = [memoryview(p).cast("B") for p in parts]
    out = aligned_empty(sum(v.nbytes for v in views))
    offset = 0
    for view in views:
        out[offset : offset + view.nbytes] = np.frombuffer(view, dtype=np.uint8)
        offset += view.nbytes
    return out.data


def _is_aligned(view: memoryview) -> bool:
    return np.frombuffer(view, dtype=np.uint8).ctypes.data % ALIGN == 0


def _write_buffered(fd: int, view: memoryview, start: int) -> None:
    while start < view.nbytes:
        start += os.write(fd, view[start:])


def _write_direct(fd: int, view: memoryview) -> None:
    """Whole blocks with ``O_DIRECT``, then the rest through the page cache: ``O_DIRECT`` cannot write a partial
    block, nor go on after a short write that ended inside one."""
    body = view.nbytes - view.nbytes % ALIGN
    done = 0
    while done < body:
        n = os.write(fd, view[done : min(body, done + _WRITE_STEP)])
        done += n
        if n % ALIGN:
            break
    fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~_O_DIRECT)
    _write_buffered(fd, view, done)


def _written_direct(tmp: Path, view: memoryview) -> bool:
    """Write ``view`` to ``tmp`` with ``O_DIRECT``. ``False`` if the file system refuses it: at ``open``, or with
    ``EINVAL`` at the first write (blocks larger than ``ALIGN``); the caller then writes it buffered, from the
    start."""
    try:
        fd = os.open(tmp, _CREATE | _O_DIRECT, 0o666)
    except OSError as exc:
        if exc.errno == errno.EINVAL:
            return False
        raise
    try:
        _write_direct(fd, view)
    except OSError as exc:
        if exc.errno == errno.EINVAL:
            return False
        raise
    finally:
        os.close(fd)
    return True


def write_file(path: Path, data: Any, *, direct: bool) -> bool:
    """Write ``data`` (bytes-like) to ``path`` atomically: to a temporary name beside it, then renamed. With
    ``direct``, through ``O_DIRECT`` where the file system takes it. Returns whether it did; ``False`` means the
    bytes went through the page cache (asked to, or the file system refused ``O_DIRECT``)."""
    view = memoryview(data).cast("B")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{uuid.uuid4().hex}.partial")  # the name zarr's LocalStore gives its own
    used_direct = bool(direct and _O_DIRECT)
    if used_direct and not _is_aligned(view):
        aligned = aligned_empty(view.nbytes)
        aligned[:] = np.frombuffer(view, dtype=np.uint8)
        view = aligned.data
    try:
        used_direct = used_direct and _written_direct(tmp, view)
        if not used_direct:
            fd = os.open(tmp, _CREATE, 0o666)  # O_TRUNC: a refused direct write may have left a part
            try:
                _write_buffered(fd, view, 0)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return used_direct


class DirectLocalStore(LocalStore):
    """zarr's ``LocalStore``, writing objects of ``min_direct_bytes`` or more with ``O_DIRECT`` (module doc)."""

    min_direct_bytes = MIN_DIRECT_BYTES
    _direct_refused = False  # set on the instance once the file system has refused O_DIRECT

    def _writes_direct(self, value: object) -> bool:
        return isinstance(value, Buffer) and len(value) >= self.min_direct_bytes and not self._direct_refused

    def _put_direct(self, key: str, value: Buffer) -> None:
        if not write_file(self.root / key, value.as_buffer_like(), direct=True):
            self._direct_refused = True
            self._report_refusal()

    def _report_refusal(self) -> None:
        device = os.stat(self.root).st_dev
        if device in _REPORTED_DEVICES:
            return
        _REPORTED_DEVICES.add(device)
        why = "the file system refused it" if HAS_O_DIRECT else "this platform has no O_DIRECT"
        log.info(
            "%s: large objects are written through the page cache, not with O_DIRECT (%s); each write then costs "
            "a copy of its bytes in system time. Nothing stored differs.",
            self.root,
            why,
        )

    async def set(self, key: str, value: Buffer) -> None:
        if not self._writes_direct(value):
            return await super().set(key, value)
        if not self._is_open:
            await self._open()
        self._check_writable()
        await asyncio.to_thread(self._put_direct, key, value)

    def set_sync(self, key: str, value: Buffer) -> None:
        if not self._writes_direct(value):
            return super().set_sync(key, value)
        self._ensure_open_sync()
        self._check_writable()
        self._put_direct(key, value)
