"""One array encoded in memory into the bytes the store would write for it, for the child scripts of
``raw_ingest.py`` (its stage table) and ``raw_codecs.py`` (its codec table): both time the same encoder, the store's
own, with the store's chunk layout and codecs, and nothing of the file system."""

from __future__ import annotations

from typing import Any

import numpy as np
import zarr

from piv3etl.config import StoreConfig
from piv3etl.store.chunking import array_layout
from piv3etl.store.shards import ShardEncoder


def in_memory_array(arr: np.ndarray, store_cfg: StoreConfig, stored: dict[str, Any] | None = None) -> zarr.Array:
    """An empty array laid out as the store lays out ``arr``, in a memory store (``stored`` if given)."""
    store = zarr.storage.MemoryStore({} if stored is None else stored)
    return zarr.create_array(store=store, **array_layout(arr.shape, arr.dtype, store_cfg))


def encode_as_stored(arr: np.ndarray, store_cfg: StoreConfig) -> int:
    """Encode ``arr`` as the store does (its shard encoder, shard by shard; zarr's own write for an array the
    encoder cannot drive) and return the stored bytes (for zarr's write, with its ~1 KB of metadata)."""
    stored: dict[str, Any] = {}
    z = in_memory_array(arr, store_cfg, stored)
    encoder = ShardEncoder.for_array(z)
    if encoder is None:
        z[...] = arr
        return sum(len(v) for v in stored.values())
    steps = encoder.shard_shape
    grid = tuple(-(-n // s) for n, s in zip(arr.shape, steps, strict=True))
    stored_bytes = 0
    for idx in np.ndindex(*grid):
        block = arr[tuple(slice(i * s, (i + 1) * s) for i, s in zip(idx, steps, strict=True))]
        stored_bytes += len(encoder.encode(block))
    return stored_bytes


def encode_through_zarr(arr: np.ndarray, store_cfg: StoreConfig) -> None:
    """The same codecs through zarr's general write path: the comparison the store's encoder is measured against."""
    in_memory_array(arr, store_cfg)[...] = arr
