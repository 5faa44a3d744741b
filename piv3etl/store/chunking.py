"""How an array is cut and compressed: chunk and shard shapes, and the codec chain per dtype and shape.

Kept apart from the writer (``zarr_store``) because the benchmarks and the schema tests ask the same questions
without writing anything.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from zarr.codecs import BloscCodec, ZstdCodec

from piv3etl.config import StoreConfig

# zarr would otherwise compare every chunk with the fill value before writing it — as much CPU as compressing it
# (measured: a 30 MP RGB image writes in 0.15 s instead of 0.27 s). An all-fill chunk (an invalid depth tile)
# is then stored, compressed to a few bytes.
ARRAY_CONFIG: Any = {"write_empty_chunks": True}  # zarr.core.array_spec.ArrayConfigParams


def tile_size(n: int, target: int) -> int:
    """The largest (even, for even ``n``) divisor of ``n`` in [target/2, target]: tiles then cover the image
    exactly — no padded edge chunks to compress and store (a 1080-row frame in 512-row chunks pads 42 %).
    Without such a divisor, ``target`` (the edge chunks are padded)."""
    if n <= target:
        return n
    for d in range(target, target // 2 - 1, -1):
        if n % d == 0 and (n % 2 or d % 2 == 0):
            return d
    return target


def chunk_layout(
    shape: tuple[int, ...], cfg: StoreConfig, tile_px: int | None = None
) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """Chunks of at most ``tile_px`` (default ``chunk_px``) square over the two image axes (``tile_size``; trailing
    channel axis whole); one shard per image. Shards must be whole multiples of the chunk, so a shard is the image
    rounded up to chunk multiples (exactly the image when the tiles divide it).
    """
    if len(shape) < 2:
        raise ValueError(f"image arrays have at least 2 dimensions, got shape {shape}")
    c = tile_px or cfg.chunk_px
    chunks = (tile_size(shape[0], c), tile_size(shape[1], c), *shape[2:])
    if not cfg.shard_images or (shape[0] <= c and shape[1] <= c):
        return chunks, None
    shards = (math.ceil(shape[0] / chunks[0]) * chunks[0], math.ceil(shape[1] / chunks[1]) * chunks[1], *shape[2:])
    return chunks, shards


def frame_layout(
    frame_shape: tuple[int, ...], dtype: np.dtype, cfg: StoreConfig
) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """The spatial chunks and shards of one frame of a frame stream: ``chunk_layout``'s tiles of ``frame_tile_px``,
    except for 8-bit frames under lossy JPEG-XL, which get one chunk per frame so no tile edge can show. Lossless
    tiles cost nothing measurable in size (0.58-0.66x the PNG bytes at ~256 px, 0.57-0.70x at ~512 px;
    bench/loader.py) and keep a training crop's read to a few small tiles.
    """
    if not cfg.rgb_lossless and np.dtype(dtype) == np.uint8:
        return tuple(frame_shape), None
    return chunk_layout(tuple(frame_shape), cfg, cfg.frame_tile_px)


@dataclass(frozen=True)
class Codecs:
    """The codec chain of one array: what ``zarr.create_array`` takes, and how the manifest describes it."""

    serializer: Any
    compressors: Any
    lossy: bool

    @property
    def kwargs(self) -> dict[str, Any]:
        return {"serializer": self.serializer, "compressors": self.compressors}

    def describe(self) -> str:
        parts = [c.to_dict() for c in (self.serializer, self.compressors) if c not in (None, "auto")]
        return json.dumps(parts, sort_keys=True)


def array_codecs(dtype: np.dtype, shape: tuple[int, ...], cfg: StoreConfig) -> Codecs:
    """8-bit RGB images and frames use ``cfg.rgb_codec``; everything else (mosaics, linear16) lossless Blosc."""
    dtype = np.dtype(dtype)
    if cfg.rgb_codec == "jpegxl" and dtype == np.uint8 and len(shape) >= 3 and shape[-1] == 3:
        from piv3etl.store.codecs import JpegXLCodec

        codec = JpegXLCodec(distance=cfg.jpegxl_distance, effort=cfg.jpegxl_effort)
        return Codecs(codec, None, lossy=not codec.lossless)
    shuffle = cfg.shuffle
    if shuffle == "auto":
        shuffle = "bitshuffle" if dtype.itemsize > 1 else "noshuffle"
    if cfg.codec == "zstd" and shuffle == "noshuffle":
        # Nothing to shuffle: plain Zstandard, whose window spans the whole chunk, is ~30 % smaller than Blosc's
        # blocked zstd on 8-bit frames, at less CPU (bench/video_ingest.py --codecs).
        return Codecs("auto", ZstdCodec(level=cfg.clevel), lossy=False)
    # StoreConfig validates both names against Blosc's (config.py); zarr's stubs want the literals.
    blosc = BloscCodec(cname=cfg.codec, clevel=cfg.clevel, shuffle=shuffle, typesize=dtype.itemsize)  # type: ignore[arg-type]
    return Codecs("auto", blosc, lossy=False)


def array_layout(shape: tuple[int, ...], dtype: Any, cfg: StoreConfig, codecs: Codecs | None = None) -> dict[str, Any]:
    """``zarr.create_array``'s arguments for one whole array as the store lays it out (an image, a mosaic): shape,
    dtype, ``chunk_layout``'s chunks and shards, the codec chain (``codecs``, or ``array_codecs``' for it), fill
    value 0 and ``ARRAY_CONFIG``. The store, the benchmarks and the tests that compare its bytes with zarr's all
    create such arrays with it."""
    shape, dtype = tuple(shape), np.dtype(dtype)
    chunks, shards = chunk_layout(shape, cfg)
    if codecs is None:
        codecs = array_codecs(dtype, shape, cfg)
    return {
        "shape": shape,
        "dtype": dtype,
        "chunks": chunks,
        "shards": shards,
        "fill_value": 0,
        "config": ARRAY_CONFIG,
        **codecs.kwargs,
    }
