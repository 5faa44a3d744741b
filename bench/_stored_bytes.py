"""One array encoded in memory into the bytes the store would write for it, for the child scripts of
``raw_ingest.py`` (its stage table) and ``raw_codecs.py`` (its codec table): both time the same encoder, the store's
own, with the store's chunk layout and codecs, and nothing of the file system."""

from __future__ import annotations

from typing import Any

import numpy as np
import zarr

from piv3etl.config import StoreConfig
from piv3etl.store.chunking import array_layout
from piv3etl.store.shards import write_shard


def in_memory_array(arr: np.ndarray, store_cfg: StoreConfig, stored: dict[str, Any] | None = None) -> zarr.Array:
    """An empty array laid out as the store lays out ``arr``, in a memory store (``stored`` if given)."""
    store = zarr.storage.MemoryStore({} if stored is None else stored)
    return zarr.create_array(store=store, **array_layout(arr.shape, arr.dtype, store_cfg))


def encode_as_stored(arr: np.ndarray, store_cfg: StoreConfig) -> int:
    """Encode ``arr`` as the store's writer does (``write_shard`` of the whole array: the shard encoder, or zarr's
    own write for an array the encoder cannot drive) and return the bytes of its chunks and shards, metadata not
    counted."""
    stored: dict[str, Any] = {}
    write_shard(in_memory_array(arr, store_cfg, stored), (0,) * arr.ndim, arr)
    return sum(len(v) for k, v in stored.items() if not k.endswith("zarr.json"))


def encode_through_zarr(arr: np.ndarray, store_cfg: StoreConfig) -> None:
    """The same codecs through zarr's general write path: the comparison the store's encoder is measured against."""
    in_memory_array(arr, store_cfg)[...] = arr
