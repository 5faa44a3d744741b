"""Random-access window reads of the store's sharded frame arrays and images, for training loaders.

zarr reads a window of a sharded array correctly, but in the shape a training loader least wants: it fetches the
shard index and then each inner chunk one after another (one round trip each, which on S3 is most of the time), and
decodes through its asyncio pipeline (thread hops per chunk). ``TiledArray`` reads the same bytes as zarr would —
the shard index by a suffix range read, each needed inner chunk by a range read — but all the ranges of one read at
once (coalesced, as obstore's ``get_ranges`` does), keeps shard indexes and chunk bytes in a per-process cache
bound in bytes (``ByteCache``), and decodes each chunk on the calling thread with one codec thread as soon as its
bytes arrive (a DataLoader worker is one core's work: nothing to oversubscribe). Layouts it does not know
(unsharded arrays, other codecs) are read through zarr itself, so every array still reads, only at zarr's speed;
tests/store/test_tiles.py checks both against zarr bit for bit.

The IO boundary: remote stores (zarr's ``ObjectStore`` / ``FsspecStore``) through the zarr store interface
(``get`` with a byte range, on zarr's own event loop); local ones with ``os.pread`` on kept-open files
(``_LocalFiles``: zarr's ``LocalStore`` costs a file open and a thread hop per range).
"""

from __future__ import annotations

import asyncio
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from piv3etl.errors import ArrayReadError, WindowError

Window = tuple[int, int, int, int]  # (y0, y1, x0, x1), end-exclusive
_EMPTY = 2**64 - 1  # the sharding codec's marker of a chunk that was never written
_LOCAL_STORES = ("LocalStore", "DirectLocalStore")  # zarr's, and ours (piv3etl.store.direct_io) over it


class ByteCache:
    """An LRU of byte strings and small arrays, bound by their total size in bytes (per process: a DataLoader
    worker keeps its own). ``max_bytes=0`` caches nothing."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max(0, int(max_bytes))
        self._items: OrderedDict[Any, Any] = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    @staticmethod
    def _nbytes(value: Any) -> int:
        return int(value.nbytes) if isinstance(value, np.ndarray) else len(value)

    def get(self, key: Any) -> Any:
        with self._lock:
            value = self._items.get(key)
            if value is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return value

    def put(self, key: Any, value: Any) -> None:
        size = self._nbytes(value)
        if size > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._size -= self._nbytes(old)
            self._items[key] = value
            self._size += size
            while self._size > self.max_bytes:
                _, evicted = self._items.popitem(last=False)
                self._size -= self._nbytes(evicted)

    @property
    def size(self) -> int:
        return self._size


Decode = Callable[[bytes], np.ndarray]
# One request: (object key, first byte, end byte, [(chunk, its first byte, its length), …]).
_Span = tuple[str, int, int, list[tuple[tuple[int, int, int], int, int]]]


def _decoder(codecs: list[dict[str, Any]], chunk_shape: tuple[int, ...], dtype: np.dtype) -> tuple[str, Decode]:
    """(codec name, bytes → array of ``chunk_shape``) for the inner codec chains the store writes; KeyError for
    any other (the caller then reads through zarr)."""
    names = [c["name"] for c in codecs]
    if names == ["piv3etl.jpegxl"]:
        import imagecodecs

        def jpegxl(data: bytes) -> np.ndarray:
            return np.asarray(imagecodecs.jpegxl_decode(data, numthreads=1), np.uint8).reshape(chunk_shape)

        return "piv3etl.jpegxl", jpegxl
    if names and names[0] == "bytes" and len(names) <= 2:
        endian = (codecs[0].get("configuration") or {}).get("endian", "little")
        wire = dtype.newbyteorder("<" if endian == "little" else ">")

        def raw(data: bytes) -> np.ndarray:
            return np.frombuffer(data, wire).astype(dtype, copy=False).reshape(chunk_shape)

        if len(names) == 1:
            return "bytes", raw
        if names[1] == "zstd":
            import numcodecs  # type: ignore[import-untyped]

            zstd = numcodecs.Zstd()
            return "zstd", lambda data: raw(zstd.decode(data))
        if names[1] == "blosc":
            from numcodecs import blosc

            return "blosc", lambda data: raw(blosc.decompress(data))
    raise KeyError(names)


@dataclass(frozen=True)
class _Layout:
    """What a read needs from an array's metadata: frame arrays (T, H, W[, C]) sharded into (F, Hs, Ws[, C])
    shards of (1, h, w[, C]) inner chunks (``lead`` 1), or images (H, W[, C]) in one shard of (h, w[, C]) tiles
    (``lead`` 0); the index at the end with a crc32c."""

    lead: int
    shape: tuple[int, ...]
    shard: tuple[int, ...]
    chunk: tuple[int, ...]
    per_shard: tuple[int, ...]
    index_bytes: int
    codec: str
    decode: Callable[[bytes], np.ndarray]

    @property
    def tile(self) -> tuple[int, int]:
        return self.chunk[self.lead], self.chunk[self.lead + 1]


def _layout(array: Any) -> _Layout | None:
    meta = array.metadata
    codecs = [c.to_dict() for c in meta.codecs]
    if getattr(meta, "zarr_format", 3) != 3 or len(codecs) != 1 or codecs[0]["name"] != "sharding_indexed":
        return None
    names = tuple(getattr(meta, "dimension_names", None) or ())
    if names[:1] == ("t",):
        lead = 1
    elif names[:2] == ("y", "x"):
        lead = 0
    else:
        return None
    config = codecs[0]["configuration"]
    shape, shard, chunk = tuple(meta.shape), tuple(meta.chunk_grid.chunk_shape), tuple(config["chunk_shape"])
    index_names = [c["name"] for c in config["index_codecs"]]
    if (
        len(shape) - lead not in (2, 3)
        or chunk[:lead] != (1,) * lead
        or shape[lead + 2 :] != chunk[lead + 2 :]
        or config.get("index_location", "end") != "end"
        or index_names != ["bytes", "crc32c"]
    ):
        return None
    try:
        codec, decode = _decoder(config["codecs"], chunk, np.dtype(array.dtype))
    except KeyError:
        return None
    per_shard = tuple(s // c for s, c in zip(shard, chunk, strict=True))
    return _Layout(lead, shape, shard, chunk, per_shard, 16 * math.prod(per_shard) + 4, codec, decode)


class _LocalFiles:
    """Byte ranges of files under a local store's root, read with ``os.pread`` on the calling thread from a few
    kept-open descriptors: zarr's ``LocalStore`` opens the file again in a worker thread for every range, ~0.6 ms a
    range here (3-4 ms of a 256² crop's 7 ms; bench/loader.py). Forked children open their own."""

    def __init__(self, root: str, keep: int = 64):
        self.root, self.keep = root, keep
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._pid = os.getpid()
        self._lock = threading.Lock()

    def _fd(self, key: str) -> int:
        if self._pid != os.getpid():
            self._fds, self._pid = OrderedDict(), os.getpid()  # the parent's descriptors are not ours to close
        fd = self._fds.get(key)
        if fd is None:
            fd = os.open(os.path.join(self.root, key), os.O_RDONLY)
            self._fds[key] = fd
            while len(self._fds) > self.keep:
                os.close(self._fds.popitem(last=False)[1])
        else:
            self._fds.move_to_end(key)
        return fd

    def read(self, key: str, start: int | None, length: int) -> bytes:
        """``length`` bytes at ``start``, or the last ``length`` bytes when ``start`` is None."""
        with self._lock:
            fd = self._fd(key)
            if start is None:
                start = max(0, os.fstat(fd).st_size - length)
            return os.pread(fd, length, start)

    def __del__(self) -> None:
        if getattr(self, "_pid", None) == os.getpid():
            for fd in self._fds.values():
                os.close(fd)


class TiledArray:
    """Window reads of one frame array or image (see the module docstring). ``path`` names it in errors;
    ``store`` is the zarr store it lives in; ``cache`` may be shared by the arrays of one process."""

    coalesce_bytes = 1 << 20  # object_store's default for coalescing ranges (obstore.get_ranges)

    def __init__(self, array: Any, store: Any, path: str, cache: ByteCache | None = None):
        self.array, self.store, self.path = array, store, path.strip("/")
        self.cache = cache if cache is not None else ByteCache(0)
        self.layout = _layout(array)
        self.shape = tuple(array.shape)
        names = tuple(getattr(array.metadata, "dimension_names", None) or ())
        # With dimension names (every array the store writes) they say whether axis 0 is time; without, the
        # caller does, by passing a frame or not.
        self.frames: bool | None = names[:1] == ("t",) if names else None
        root = getattr(store, "root", None)
        self._local = _LocalFiles(str(root)) if type(store).__name__ in _LOCAL_STORES and root is not None else None

    def __repr__(self) -> str:
        codec = self.layout.codec if self.layout else "read through zarr"
        return f"TiledArray({self.path!r}, shape={self.shape}, {codec})"

    def check(self, frame: int | None, window: Window | None) -> Window:
        """``window`` (or the whole frame) as (y0, y1, x0, x1), or a ``WindowError`` naming the array."""
        frames = self.frames if self.frames is not None else frame is not None
        lead = 1 if frames else 0
        h, w = self.shape[lead], self.shape[lead + 1]
        if frames and (frame is None or not 0 <= frame < self.shape[0]):
            raise WindowError(f"{self.path}: frame {frame} outside 0–{self.shape[0] - 1} (shape {self.shape})")
        if not frames and frame is not None:
            raise WindowError(f"{self.path} is one image (shape {self.shape}): read it with frame=None")
        if window is None:
            return 0, h, 0, w
        y0, y1, x0, x1 = (int(v) for v in window)
        if not (0 <= y0 < y1 <= h and 0 <= x0 < x1 <= w):
            raise WindowError(
                f"{self.path}: window rows {y0}–{y1}, columns {x0}–{x1} is not inside a frame of {h}×{w} "
                f"(array shape {self.shape})"
            )
        return y0, y1, x0, x1

    def read(self, frame: int | None, window: Window | None = None) -> np.ndarray:
        """Frame ``frame`` (None for an image) cut to ``window``."""
        return self.read_many([(frame, window)])[0]

    def read_many(self, requests: list[tuple[int | None, Window | None]]) -> list[np.ndarray]:
        """Each (frame, window) of ``requests``, their byte ranges fetched concurrently in one go."""
        windows = [(frame, self.check(frame, window)) for frame, window in requests]
        if self.layout is None:
            return [
                np.asarray(self.array[((f,) if f is not None else ()) + (slice(y0, y1), slice(x0, x1))])
                for f, (y0, y1, x0, x1) in windows
            ]
        th, tw = self.layout.tile
        wanted: dict[tuple[int, int, int], None] = {}
        for frame, (y0, y1, x0, x1) in windows:
            for cy in range(y0 // th, (y1 - 1) // th + 1):
                for cx in range(x0 // tw, (x1 - 1) // tw + 1):
                    wanted[(frame or 0, cy, cx)] = None
        tiles = self._tiles(list(wanted))
        out = []
        for frame, (y0, y1, x0, x1) in windows:
            result = np.empty((y1 - y0, x1 - x0, *self.layout.chunk[self.layout.lead + 2 :]), self.array.dtype)
            for cy in range(y0 // th, (y1 - 1) // th + 1):
                for cx in range(x0 // tw, (x1 - 1) // tw + 1):
                    tile = tiles[(frame or 0, cy, cx)]
                    ty, tx = cy * th, cx * tw
                    a, b, c, d = max(y0, ty), min(y1, ty + th), max(x0, tx), min(x1, tx + tw)
                    result[a - y0 : b - y0, c - x0 : d - x0] = tile[a - ty : b - ty, c - tx : d - tx]
            out.append(result)
        return out

    # -- fetching ----------------------------------------------------------------------------------------------

    def _shard_of(self, chunk: tuple[int, int, int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
        lay = self.layout
        assert lay is not None
        trailing = [0] * (len(lay.shape) - lay.lead - 2)
        coords = (*((chunk[0],) if lay.lead else ()), chunk[1], chunk[2], *trailing)
        shard = tuple(c // p for c, p in zip(coords, lay.per_shard, strict=True))
        inner = tuple(c % p for c, p in zip(coords, lay.per_shard, strict=True))
        return shard, inner

    def _key(self, shard: tuple[int, ...]) -> str:
        key = self.array.metadata.encode_chunk_key(shard)
        return f"{self.path}/{key}" if self.path else key

    def _tiles(self, chunks: list[tuple[int, int, int]]) -> dict[tuple[int, int, int], np.ndarray]:
        """(frame, tile row, tile column) → the decoded tile (h, w[, C]): shard indexes and chunk bytes from the
        cache, or fetched, all missing ones at once; each fetched range is decoded as soon as it arrives, while
        the others are still on their way (on S3 the fetch and the decode overlap)."""
        lay = self.layout
        assert lay is not None
        located = {c: self._shard_of(c) for c in chunks}
        shards = sorted({shard for shard, _ in located.values()})
        indexes = {s: self.cache.get(("index", self.path, s)) for s in shards}
        missing = [s for s, index in indexes.items() if index is None]
        if missing:
            for s, index in zip(missing, self._fetch_indexes(missing), strict=True):
                indexes[s] = index
                self.cache.put(("index", self.path, s), index)
        tile_shape = lay.chunk[lay.lead :]
        tiles: dict[tuple[int, int, int], np.ndarray] = {}
        wanted: list[tuple[tuple[int, int, int], str, int, int]] = []
        for chunk, (shard, inner) in located.items():
            offset, length = (int(v) for v in indexes[shard][inner])
            if offset == _EMPTY:  # never written: the fill value (0 for every array of the store)
                tiles[chunk] = np.zeros(tile_shape, self.array.dtype)
                continue
            wanted.append((chunk, self._key(shard), offset, length))
        cached, to_fetch = {}, []
        for w in wanted:
            blob = self.cache.get(("chunk", self.path, w[0]))
            if blob is None:
                to_fetch.append(w)
            else:
                cached[w[0]] = blob
        fetching = self._start_fetches(to_fetch)  # on their way while the cached tiles decode
        for chunk, blob in cached.items():
            tiles[chunk] = self._decode(chunk, located[chunk], blob)
        for chunks_in_span in fetching:
            for chunk, blob in chunks_in_span:
                self.cache.put(("chunk", self.path, chunk), blob)
                tiles[chunk] = self._decode(chunk, located[chunk], blob)
        return tiles

    def _decode(
        self, chunk: tuple[int, int, int], where: tuple[tuple[int, ...], tuple[int, ...]], blob: bytes
    ) -> np.ndarray:
        lay = self.layout
        assert lay is not None
        try:
            return lay.decode(blob).reshape(lay.chunk[lay.lead :])
        except Exception as exc:
            shard, inner = where
            frame = f"frame {chunk[0]}, " if lay.lead else ""
            raise ArrayReadError(
                f"{self.path}: chunk {inner} of shard {'/'.join(map(str, shard))} ({frame}tile row {chunk[1]}, "
                f"column {chunk[2]}) does not decode with codec {lay.codec}: {type(exc).__name__}: {exc}; "
                "`piv3etl verify` checks every chunk of the store"
            ) from exc

    async def _get(self, key: str, byte_range: Any) -> bytes | None:
        """The bytes of ``key`` in ``byte_range``; None when the object does not exist (zarr's fill value)."""
        from zarr.core.buffer import default_buffer_prototype

        try:
            buffer = await self.store.get(key, prototype=default_buffer_prototype(), byte_range=byte_range)
        except Exception as exc:
            raise ArrayReadError(f"{self.path}: could not read {key}: {type(exc).__name__}: {exc}") from exc
        return None if buffer is None else buffer.to_bytes()

    def _get_local(self, key: str, start: int | None, length: int) -> bytes | None:
        assert self._local is not None
        try:
            return self._local.read(key, start, length)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise ArrayReadError(f"{self.path}: could not read {key}: {exc}") from exc

    def _fetch_indexes(self, shards: list[tuple[int, ...]]) -> list[np.ndarray]:
        from zarr.abc.store import SuffixByteRequest
        from zarr.core.sync import sync

        lay = self.layout
        assert lay is not None
        if self._local is not None:
            blobs = [self._get_local(self._key(s), None, lay.index_bytes) for s in shards]
        else:
            blobs = sync(self._gather([(self._key(s), SuffixByteRequest(lay.index_bytes)) for s in shards]))
        return [self._parse_index(shard, blob) for shard, blob in zip(shards, blobs, strict=True)]

    def _parse_index(self, shard: tuple[int, ...], blob: bytes | None) -> np.ndarray:
        import google_crc32c

        lay = self.layout
        assert lay is not None
        if blob is None:  # a shard never written: every chunk in it is the fill value, as zarr reads it
            return np.full((*lay.per_shard, 2), _EMPTY, np.uint64)
        body, crc = blob[:-4], int.from_bytes(blob[-4:], "little")
        if len(blob) != lay.index_bytes or google_crc32c.value(body) != crc:
            raise ArrayReadError(
                f"{self.path}: the index of shard {'/'.join(map(str, shard))} fails its crc32c check "
                "(a damaged or truncated shard); `piv3etl verify` finds it too"
            )
        return np.frombuffer(body, "<u8").reshape(*lay.per_shard, 2)

    def _start_fetches(
        self, wanted: list[tuple[tuple[int, int, int], str, int, int]]
    ) -> Iterator[list[tuple[tuple[int, int, int], bytes]]]:
        """Fetch the bytes of each (chunk, key, start, length) as few requests: ranges of one object closer than
        ``coalesce_bytes`` are read as one (a crop's tiles in a row lie back to back in the shard, a whole frame's
        tiles all do), as obstore's ``get_ranges`` does, since on S3 a request costs more than the bytes. All the
        requests go out now; the iterator yields each request's chunks as it completes."""
        merged: list[_Span] = []
        for chunk, key, start, n in sorted(wanted, key=lambda w: (w[1], w[2])):
            if merged and merged[-1][0] == key and start - merged[-1][2] <= self.coalesce_bytes:
                key_, a, b, members = merged[-1]
                merged[-1] = (key_, a, max(b, start + n), [*members, (chunk, start, n)])
            else:
                merged.append((key, start, start + n, [(chunk, start, n)]))

        def cut(span: _Span, blob: bytes | None) -> list[tuple[tuple[int, int, int], bytes]]:
            key, a, b, members = span
            if blob is None or len(blob) != b - a:
                raise ArrayReadError(f"{self.path}: {key} ends before byte {b} (a truncated or missing shard)")
            return [(chunk, blob[start - a : start - a + n]) for chunk, start, n in members]

        if self._local is not None:
            return (cut(span, self._get_local(span[0], span[1], span[2] - span[1])) for span in merged)
        if not merged:
            return iter(())
        import concurrent.futures

        from zarr.abc.store import RangeByteRequest
        from zarr.core.sync import _get_loop

        loop = _get_loop()  # zarr's own IO loop: the remote stores' clients belong to it
        futures = {
            asyncio.run_coroutine_threadsafe(self._get(span[0], RangeByteRequest(span[1], span[2])), loop): span
            for span in merged
        }
        return (cut(futures[f], f.result()) for f in concurrent.futures.as_completed(futures))

    async def _gather(self, requests: list[tuple[str, Any]]) -> list[bytes | None]:
        """Every (key, byte range) at once: on S3 one round trip's time for all of them, not one each."""
        return list(await asyncio.gather(*(self._get(key, byte_range) for key, byte_range in requests)))


def damaged_chunks(array: Any, store: Any, path: str, limit: int = 5) -> list[str]:
    """What ``verify`` says about an array that does not decode: up to ``limit`` of its chunks that fail, each
    named as a training loader's error names it (``ArrayReadError``: shard, chunk, codec). Empty when the layout
    is not one ``TiledArray`` reads chunk by chunk (the caller reports the array as a whole then)."""
    tiled = TiledArray(array, store, path)
    lay = tiled.layout
    if lay is None:
        return []
    th, tw = lay.tile
    rows, cols = -(-tiled.shape[lay.lead] // th), -(-tiled.shape[lay.lead + 1] // tw)
    found: list[str] = []
    for frame in range(tiled.shape[0]) if lay.lead else [None]:
        for cy in range(rows):
            for cx in range(cols):
                try:
                    tiled._tiles([(frame or 0, cy, cx)])
                except ArrayReadError as exc:
                    found.append(str(exc))
                    if len(found) >= limit:
                        return found
    return found
