"""Whole shards encoded by the calling thread with zarr's own codecs, without zarr's asynchronous write path.

Every array of the store is written one whole shard at a time (an image is one shard; a frame stream writes each
time shard once). For such a write zarr still takes its general path: it asks for the shard it is about to
replace, allocates a fill-valued shard buffer, copies the data into it, and hands every chunk to its thread pool
through its event loop. In five runs of ``python bench/raw_ingest.py`` (2026-12-20), which times both on the same
30 MP and 20 MP photos, the developed image and the mosaic took 1.24-1.62x the CPU through zarr's path that they
take here.

``ShardEncoder`` produces the bytes zarr would store: chunks in zarr's Morton order, edge chunks padded with the
fill value, chunks outside the written block left out of the index, the index encoded by the array's index codecs.
Readers, the checksums of stored files and the store's contents are exactly what zarr's writer gives
(``tests/store/test_shards.py`` compares every stored byte). It drives the codecs through their synchronous
``_encode_sync``, which every codec zarr ships and ``piv3etl.jpegxl`` implement. ``for_array`` returns ``None``
for an array it cannot encode (not sharded, a codec without a synchronous encoder or one that reshapes the
chunk, all-fill chunks to be dropped), and ``write_shard`` then lets zarr write it.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
from zarr.abc.codec import ArrayArrayCodec
from zarr.codecs.sharding import ShardingCodec, ShardingCodecIndexLocation
from zarr.core.array_spec import ArrayConfig, ArraySpec
from zarr.core.buffer import Buffer, default_buffer_prototype
from zarr.core.buffer.cpu import NDBuffer
from zarr.core.dtype import UInt64
from zarr.core.indexing import morton_order_iter
from zarr.core.sync import sync

from piv3etl.store.direct_io import aligned_join

_EMPTY = np.uint64(2**64 - 1)  # an index entry for a chunk the shard does not hold
_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()  # frame streams write shards from several threads


def _encode_chain(codecs: tuple[Any, ...], data: Any, spec: ArraySpec) -> Buffer:
    for codec in codecs:
        data = codec._encode_sync(data, spec)
    return data


def _encoder_threads() -> int:
    """Threads for one shard's chunks: zarr's own pool size (a worker's share of the host's cores, flows/_env.py);
    zarr's default (unset) is its cores + 4 threads, which a single writing thread has no use for beyond the cores."""
    configured = zarr.config.get("threading.max_workers", None)
    return max(1, int(configured) if configured else len(os.sched_getaffinity(0)))


def _pool(threads: int) -> ThreadPoolExecutor:
    with _pools_lock:
        if threads not in _pools:
            _pools[threads] = ThreadPoolExecutor(threads, thread_name_prefix="piv3etl-shard")
        return _pools[threads]


@dataclass(frozen=True)
class ShardEncoder:
    """Encodes one shard of ``array`` from the block of data it holds."""

    array: Any  # zarr.Array
    sharding: ShardingCodec
    shard_shape: tuple[int, ...]
    chunk_spec: ArraySpec

    @classmethod
    def for_array(cls, array: Any) -> ShardEncoder | None:
        meta = array.metadata
        codecs: tuple[Any, ...] = tuple(getattr(meta, "codecs", ()))  # zarr v2 arrays have none
        if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec):
            return None
        sharding = codecs[0]
        chain = (*sharding.codecs, *sharding.index_codecs)
        if not all(callable(getattr(c, "_encode_sync", None)) for c in chain):
            return None
        if any(isinstance(c, ArrayArrayCodec) for c in chain):  # one chunk spec for every codec holds without them
            return None
        if not array.config.write_empty_chunks:  # zarr would drop all-fill chunks; this encoder stores them
            return None
        spec = ArraySpec(
            shape=tuple(sharding.chunk_shape),
            dtype=meta.data_type,
            fill_value=meta.fill_value,
            config=array.config,
            prototype=default_buffer_prototype(),
        )
        return cls(array, sharding, tuple(meta.chunk_grid.chunk_shape), spec)

    @property
    def chunks_per_shard(self) -> tuple[int, ...]:
        return tuple(s // c for s, c in zip(self.shard_shape, self.sharding.chunk_shape, strict=True))

    def key(self, shard_coords: tuple[int, ...]) -> str:
        return f"{self.array.path}/{self.array.metadata.encode_chunk_key(shard_coords)}"

    def _chunks(self, block: np.ndarray) -> Iterator[tuple[tuple[int, ...], np.ndarray]]:
        """(local chunk coordinates, chunk data padded to the chunk shape) in zarr's Morton order, for the chunks
        that start inside ``block``; the others are not written, as zarr leaves them out."""
        chunk_shape = tuple(self.sharding.chunk_shape)
        for coords in morton_order_iter(self.chunks_per_shard):
            start = tuple(i * c for i, c in zip(coords, chunk_shape, strict=True))
            if any(s >= n for s, n in zip(start, block.shape, strict=True)):
                continue
            part = block[tuple(slice(s, s + c) for s, c in zip(start, chunk_shape, strict=True))]
            if part.shape != chunk_shape:  # the array's edge: zarr pads the chunk with the fill value
                padded = np.full(chunk_shape, self.chunk_spec.fill_value, dtype=block.dtype)
                padded[tuple(slice(0, n) for n in part.shape)] = part
                part = padded
            yield coords, part

    def _encode_chunk(self, data: np.ndarray) -> np.ndarray:
        """The chunk's encoded bytes as a uint8 view of the codec's output (``aligned_join`` copies them once)."""
        encoded = _encode_chain(self.sharding.codecs, NDBuffer.from_numpy_array(data), self.chunk_spec)
        return encoded.as_numpy_array()

    def _encode_index(self, index: np.ndarray) -> bytes:
        spec = ArraySpec(
            shape=index.shape,
            dtype=UInt64(endianness="little"),
            fill_value=_EMPTY,
            config=ArrayConfig(order="C", write_empty_chunks=False),
            prototype=default_buffer_prototype(),
        )
        return _encode_chain(self.sharding.index_codecs, NDBuffer.from_numpy_array(index), spec).to_bytes()

    def encode(self, block: np.ndarray) -> memoryview:
        """The stored bytes of a shard whose data is ``block``: the whole shard, or its leading part at the end of
        the array (an image smaller than whole chunks, the last frames of a stream). In memory aligned for
        ``O_DIRECT``, which a local store writes it with (``piv3etl.store.direct_io``)."""
        if block.ndim != len(self.shard_shape) or any(
            b > s for b, s in zip(block.shape, self.shard_shape, strict=True)
        ):
            raise ValueError(f"a block of shape {block.shape} does not fit a shard of shape {self.shard_shape}")
        chunks = list(self._chunks(block))
        threads = min(_encoder_threads(), len(chunks))
        if threads > 1:  # the codecs release the GIL while they compress
            encoded = list(_pool(threads).map(self._encode_chunk, (data for _, data in chunks)))
        else:
            encoded = [self._encode_chunk(data) for _, data in chunks]
        index = np.full((*self.chunks_per_shard, 2), _EMPTY, dtype="<u8")
        offset = 0
        for (coords, _), payload in zip(chunks, encoded, strict=True):
            index[coords] = (offset, len(payload))
            offset += len(payload)
        if self.sharding.index_location == ShardingCodecIndexLocation.start:
            shift = len(self._encode_index(index))  # the index's size does not depend on its values
            index[index[..., 0] != _EMPTY, 0] += np.uint64(shift)
            return aligned_join([self._encode_index(index), *encoded])
        return aligned_join([*encoded, self._encode_index(index)])


def shard_coords_of(start: tuple[int, ...], shard_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The grid coordinates of the shard that starts at element ``start``."""
    if any(o % s for o, s in zip(start, shard_shape, strict=True)):
        raise ValueError(f"{start} is not the start of a shard of shape {shard_shape}")
    return tuple(o // s for o, s in zip(start, shard_shape, strict=True))


def write_shard(array: Any, start: tuple[int, ...], block: np.ndarray) -> None:
    """Write ``block``, the data of the one shard of ``array`` that starts at element ``start``, to the array's own
    store: encoded by this thread into the bytes zarr would store, or by zarr when ``ShardEncoder`` cannot drive
    the array."""
    encoder = ShardEncoder.for_array(array)
    if encoder is None:
        array[tuple(slice(o, o + n) for o, n in zip(start, block.shape, strict=True))] = block
        return
    key = encoder.key(shard_coords_of(start, encoder.shard_shape))
    sync(array.store.set(key, default_buffer_prototype().buffer.from_bytes(encoder.encode(block))))
