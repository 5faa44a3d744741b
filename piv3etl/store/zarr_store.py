"""The array half of the output store: ``STORE/data.zarr`` (Zarr v3).

Arrays become visible only when complete: a group of arrays is written into ``STORE/.staging/<id>/`` (a Zarr
hierarchy of its own) and then moved into place with one ``rename`` — atomic on a POSIX file system. Group paths
carry the unit's cache key, so a committed path is never rewritten with other content, and a unit that was
committed by a crashed run is found and reused instead of written twice.

Layout (the contract is ``schemas/zarr_layout.v1.json``)::

    data.zarr/                                 root group, attributes {"piv3etl_layout": 1, ...}
      images/<camera>/<scene>/<stem>-<key10>/  one group per image, attributes = provenance
        image      (H, W, 3) uint8    developed sRGB (raw) or decoded JPEG/PNG
        mosaic     (H, W) uint16      Bayer mosaic, visible area, sensor units (raws only)
        linear16   (H, W, 3) uint16   linear RGB (raws, with --linear16)
        jpeg       (H, W, 3) uint8    decoded JPEG companion of a raw
      videos/<camera>/<scene>/<stem>-<key10>/
        frames     (T, H, W, 3) uint8 decoded video frames, written one whole shard at a time
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import time
import uuid
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec
from zarr.storage import LocalStore

from piv3etl import __version__
from piv3etl.config import StoreConfig
from piv3etl.errors import StoreError, StoreLayoutError
from piv3etl.hashing import sha256_array
from piv3etl.store.durable import fsync_dir, fsync_tree

log = logging.getLogger(__name__)

LAYOUT_VERSION = 1
DATA_DIR = "data.zarr"
STAGING_DIR = ".staging"
MANIFEST_DIR = "manifests"
# zarr would otherwise compare every chunk with the fill value before writing it — as much CPU as compressing it
# (measured: a 30 MP RGB image writes in 0.15 s instead of 0.27 s). An all-fill chunk (an invalid depth tile)
# is then stored, compressed to a few bytes.
ARRAY_CONFIG = {"write_empty_chunks": True}


@dataclass(frozen=True)
class ArrayInfo:
    """What was written for one array: becomes a row of the ``arrays`` manifest."""

    path: str
    kind: str
    dtype: str
    shape: list[int]
    chunks: list[int]
    shards: list[int] | None
    codec: str
    sha256: str
    nbytes: int
    stored_bytes: int
    lossy: bool = False
    # "values": sha256 of the array values (C order). "stored_files" (``stored_files_sha256``): of its stored
    # files — frame streams (each shard is hashed by the thread that wrote it) and lossy arrays, whose values
    # differ from what was written by design. "stored_bytes" (``stored_sha256``): older stores' file hash.
    checksum_of: str = "values"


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


def chunk_layout(shape: tuple[int, ...], cfg: StoreConfig) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """Chunks of at most ``chunk_px`` square over the two image axes (``tile_size``; trailing channel axis
    whole); one shard per image. Shards must be whole multiples of the chunk, so a shard is the image rounded up to
    chunk multiples (exactly the image when the tiles divide it).
    """
    if len(shape) < 2:
        raise ValueError(f"image arrays have at least 2 dimensions, got shape {shape}")
    c = cfg.chunk_px
    chunks = (tile_size(shape[0], c), tile_size(shape[1], c), *shape[2:])
    if not cfg.shard_images or (shape[0] <= c and shape[1] <= c):
        return chunks, None
    shards = (math.ceil(shape[0] / chunks[0]) * chunks[0], math.ceil(shape[1] / chunks[1]) * chunks[1], *shape[2:])
    return chunks, shards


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
    return Codecs("auto", BloscCodec(cname=cfg.codec, clevel=cfg.clevel, shuffle=shuffle, typesize=dtype.itemsize),
                  lossy=False)


Window = tuple[int, int, int, int]  # (y0, y1, x0, x1) in pixels, end-exclusive


def read_window(arr: Any, frame: int | None = None, window: Window | None = None) -> np.ndarray:
    """Pixels of one frame of a (T, H, W, …) array (``frame``), or of an (H, W, …) image (``frame=None``), cut to
    ``window``: zarr reads only the chunks the window touches."""
    index: tuple = () if frame is None else (frame,)
    if window is not None:
        y0, y1, x0, x1 = window
        index += (slice(y0, y1), slice(x0, x1))
    return np.asarray(arr[index] if index else arr[...])


def stored_sha256(path: Path) -> str:
    """sha256 over an array's stored files (relative name and bytes, in sorted order): ``checksum_of =
    stored_bytes``, what stores written before ``stored_files`` carry; verify still checks it."""
    h = hashlib.sha256()
    for f in _stored_files(path):
        h.update(f.relative_to(path).as_posix().encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
    return h.hexdigest()


def _stored_files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file() and p.name != "zarr.json")


def file_digest(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def stored_files_sha256(path: Path, known: dict[str, tuple[int, int, str]] | None = None) -> str:
    """sha256 of the lines ``<relative name> <sha256 of the file>`` of an array's stored files, sorted by name
    (``checksum_of = stored_files``). Unlike one hash over all bytes, the file digests can be taken while the
    array is written (shard by shard, in parallel); ``known`` maps a name to (size, mtime_ns, digest) taken
    then, and a file whose size or mtime no longer matches is hashed again."""
    lines = []
    for f in _stored_files(path):
        name, st = f.relative_to(path).as_posix(), f.stat()
        seen = (known or {}).get(name)
        digest = seen[2] if seen and seen[:2] == (st.st_size, st.st_mtime_ns) else file_digest(f)
        lines.append(f"{name} {digest}\n")
    return hashlib.sha256("".join(lines).encode()).hexdigest()


def _digests_under(root: Path, sub: Path) -> dict[str, tuple[int, int, str]]:
    """(size, mtime_ns, sha256) of every file under ``root/sub``, keyed by its name relative to ``root``."""
    out = {}
    for f in (root / sub).rglob("*"):
        if f.is_file():
            st = f.stat()
            out[f.relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns, file_digest(f))
    return out


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, path)


class StagedGroup:
    """A group being written in staging; ``commit()`` moves it into data.zarr in one rename."""

    def __init__(self, store: "ArrayStore", final_path: str, attributes: dict[str, Any], cfg: StoreConfig):
        self._store = store
        self.final_path = final_path
        self._cfg = cfg
        self._dir = store.staging / f"{uuid.uuid4().hex}"
        self._local = LocalStore(self._dir)
        zarr.create_group(store=self._local, attributes=attributes, zarr_format=3)
        self._written: list[tuple[str, ArrayInfo]] = []

    def write(self, name: str, data: np.ndarray, *, kind: str, dims: tuple[str, ...],
              attributes: dict[str, Any] | None = None) -> ArrayInfo:
        """Write one whole array (shard-aligned by construction: the whole image in one call)."""
        if len(dims) != data.ndim:
            raise ValueError(f"{name}: {len(dims)} dimension names for a {data.ndim}-d array")
        chunks, shards = chunk_layout(data.shape, self._cfg)
        codecs = array_codecs(data.dtype, data.shape, self._cfg)
        arr = zarr.create_array(
            store=self._local, name=name, shape=data.shape, dtype=data.dtype, chunks=chunks, shards=shards,
            **codecs.kwargs, fill_value=0, dimension_names=dims,
            attributes={"kind": kind, **(attributes or {})}, config=ARRAY_CONFIG,
        )
        arr[...] = data
        info = ArrayInfo(
            path=f"{self.final_path}/{name}", kind=kind, dtype=str(data.dtype), shape=list(data.shape),
            chunks=list(chunks), shards=list(shards) if shards else None, codec=codecs.describe(),
            sha256=stored_files_sha256(self._dir / name) if codecs.lossy else sha256_array(data),
            nbytes=int(data.nbytes), stored_bytes=_dir_bytes(self._dir / name), lossy=codecs.lossy,
            checksum_of="stored_files" if codecs.lossy else "values",
        )
        self._record(name, info)
        return info

    def stream(self, name: str, frame_shape: tuple[int, ...], *, kind: str, dims: tuple[str, ...],
               frames_per_shard: int, attributes: dict[str, Any] | None = None,
               writer: ThreadPoolExecutor | None = None, **options: Any) -> "FrameStream":
        """An array that grows along axis 0 one frame at a time (see ``FrameStream`` for ``options``)."""
        return FrameStream(self, name, frame_shape, kind=kind, dims=dims, frames_per_shard=frames_per_shard,
                           attributes=attributes, writer=writer, **options)

    def _record(self, name: str, info: ArrayInfo) -> None:
        self._written.append((name, info))

    def commit(self) -> list[ArrayInfo]:
        final = self._store.data / self.final_path
        self._store.ensure_parent_groups(self.final_path)
        if self._cfg.fsync:
            fsync_tree(self._dir)  # durable before visible
        try:
            os.rename(self._dir, final)
        except OSError:
            if (final / "zarr.json").exists():
                # Committed earlier (same cache key → same content), e.g. by a run that died before its
                # manifest rows were written. Keep the committed copy.
                log.info("array group %s already committed; reusing it", self.final_path)
                shutil.rmtree(self._dir, ignore_errors=True)
            else:
                raise
        if self._cfg.fsync:
            fsync_dir(final.parent)
        return [info for _, info in self._written]

    def abort(self) -> None:
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "StagedGroup":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


class FrameStream:
    """Appends frames (uint8 (H, W, C) by default; any dtype/shape) to a (T, …) array inside a staged group.

    Frames are collected into whole shards of ``frames_per_shard`` and each shard is written exactly once, by one
    call (several writers into one shard corrupt it silently). With a ``writer`` pool the writes (compression and
    file writes) overlap the caller's decoding, up to ``in_flight`` shards at a time — each to its own shard, and
    the array is sized ahead (``expected_frames``, doubling when exceeded while no write is in flight), so
    concurrent writes never race a resize. ``in_flight + 1`` preallocated shard buffers rotate, and ``slot()``
    lets a decoder write a frame straight into its place: no per-frame copies, and memory stays bounded whatever
    the length.
    """

    def __init__(self, staged: StagedGroup, name: str, frame_shape: tuple[int, ...], *, kind: str,
                 dims: tuple[str, ...], frames_per_shard: int, attributes: dict[str, Any] | None,
                 writer: ThreadPoolExecutor | None, dtype: Any = np.uint8, in_flight: int = 2,
                 expected_frames: int | None = None):
        if len(dims) != len(frame_shape) + 1:
            raise ValueError(f"{name}: {len(dims)} dimension names for {len(frame_shape) + 1}-d frames")
        self._staged, self.name, self.kind = staged, name, kind
        self.frame_shape, self.dims, self.dtype = tuple(frame_shape), dims, np.dtype(dtype)
        self.frames_per_shard = max(1, frames_per_shard)
        spatial_chunks, spatial_shards = chunk_layout(self.frame_shape, staged._cfg)
        if staged._cfg.rgb_codec == "jpegxl" and self.dtype == np.uint8:
            spatial_chunks = self.frame_shape  # one image per chunk: the codec sees whole frames
            spatial_shards = None
        self.chunks = (1, *spatial_chunks)
        self.shards = (self.frames_per_shard, *(spatial_shards or self.frame_shape))
        self._codecs = array_codecs(self.dtype, self.frame_shape, staged._cfg)
        self._attributes = {"kind": kind, **(attributes or {})}
        self._array: zarr.Array | None = None
        self._capacity = max(self.frames_per_shard, expected_frames or 0)
        self._in_flight_max = max(1, in_flight) if writer is not None else 1
        self._buffers = [np.empty((self.frames_per_shard, *self.frame_shape), self.dtype)]
        self._pending: list[Future] = []
        self._fill = 0  # frames in the current buffer
        self._count = 0
        self._writer = writer
        self._digests: dict[str, tuple[int, int, str]] = {}  # of the shard files written so far

    def slot(self) -> np.ndarray:
        """The place of the next frame (write it, then ``append(slot)``); valid until the next ``slot()``."""
        return self._buffers[0][self._fill]

    def append(self, frame: np.ndarray) -> None:
        if frame.shape != self.frame_shape or frame.dtype != self.dtype:
            raise ValueError(f"{self.name}: frame {self._count} is {frame.dtype}{frame.shape}, "
                             f"expected {self.dtype}{self.frame_shape}")
        target = self._buffers[0][self._fill]
        if not np.shares_memory(frame, target):
            target[...] = frame
        self._fill += 1
        self._count += 1
        if self._fill == self.frames_per_shard:
            self._flush()

    def _drain(self) -> None:
        for future in self._pending:
            future.result()
        self._pending = []

    def _ensure_array(self, end: int) -> None:
        """Create or grow the array in this thread, never while a write is in flight."""
        if self._array is None:
            self._capacity = max(self._capacity, end)
            self._array = zarr.create_array(
                store=self._staged._local, name=self.name, shape=(self._capacity, *self.frame_shape),
                dtype=self.dtype, chunks=self.chunks, shards=self.shards, **self._codecs.kwargs, fill_value=0,
                dimension_names=self.dims, attributes=self._attributes, config=ARRAY_CONFIG)
        elif end > self._capacity:
            self._drain()
            self._capacity = max(end, 2 * self._capacity)
            self._array.resize((self._capacity, *self.frame_shape))

    def _flush(self) -> None:
        if not self._fill:
            return
        block, start = self._buffers[0][: self._fill], self._count - self._fill
        self._ensure_array(start + self._fill)
        if self._writer is None:
            self._write_shard(start, block)
        else:
            self._pending.append(self._writer.submit(self._write_shard, start, block))
            if len(self._buffers) < self._in_flight_max + 1:
                self._buffers.append(np.empty_like(self._buffers[0]))
            if len(self._pending) >= self._in_flight_max:  # the next buffer to fill is the oldest one written
                self._pending.pop(0).result()
        self._buffers.append(self._buffers.pop(0))
        self._fill = 0

    def _write_shard(self, start: int, block: np.ndarray) -> None:
        """Write one time shard and hash its files while they are in the page cache (in the writer thread,
        overlapping the decoding of the next shard, rather than re-reading the whole array at the end)."""
        self._array[start : start + len(block)] = block
        shard = Path("c") / str(start // self.frames_per_shard)  # zarr's default keys: c/<t>/<y>/<x>/<c>
        self._digests.update(_digests_under(self._staged._dir / self.name, shard))

    def close(self) -> ArrayInfo:
        """Write the last (partial) shard and describe the array. A stream with no frame writes nothing."""
        self._flush()
        self._drain()
        if self._array is None:
            raise ValueError(f"{self.name}: no frames were appended")
        if self._capacity != self._count:
            self._array.resize((self._count, *self.frame_shape))  # drops the unused shards
        info = ArrayInfo(
            path=f"{self._staged.final_path}/{self.name}", kind=self.kind, dtype=str(self.dtype),
            shape=[self._count, *self.frame_shape], chunks=list(self.chunks), shards=list(self.shards),
            codec=self._codecs.describe(),
            sha256=stored_files_sha256(self._staged._dir / self.name, self._digests),
            nbytes=self._count * int(np.prod(self.frame_shape)) * self.dtype.itemsize,
            stored_bytes=_dir_bytes(self._staged._dir / self.name), lossy=self._codecs.lossy,
            checksum_of="stored_files")
        self._staged._record(self.name, info)
        return info

    @property
    def count(self) -> int:
        return self._count


class ArrayStore:
    """``STORE/data.zarr`` plus its staging area."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.data = self.root / DATA_DIR
        self.staging = self.root / STAGING_DIR

    @classmethod
    def open(cls, root: str | os.PathLike, *, create: bool = True) -> "ArrayStore":
        store = cls(root)
        meta = store.data / "zarr.json"
        if not meta.exists():
            if not create:
                raise StoreError(f"{store.root}: no piv3etl store here (missing {DATA_DIR}/zarr.json); run ingest")
            store.root.mkdir(parents=True, exist_ok=True)
            zarr.create_group(store=LocalStore(store.data), zarr_format=3, attributes={
                "piv3etl_layout": LAYOUT_VERSION, "created_by": f"piv3etl {__version__}",
                "layout_schema": f"zarr_layout.v{LAYOUT_VERSION}.json",
            })
        store.check_layout()
        store.staging.mkdir(exist_ok=True)
        return store

    def check_layout(self) -> None:
        try:
            attrs = json.loads((self.data / "zarr.json").read_text()).get("attributes", {})
        except (OSError, ValueError) as exc:
            raise StoreLayoutError(f"{self.data}: unreadable root metadata ({exc})") from exc
        version = attrs.get("piv3etl_layout")
        if version != LAYOUT_VERSION:
            raise StoreLayoutError(
                f"{self.data}: store layout version {version!r}, this piv3etl writes version {LAYOUT_VERSION}; "
                "use a new --store or the piv3etl release that wrote it"
            )

    def ensure_parent_groups(self, path: str) -> None:
        """Create the zarr.json of every intermediate group of ``path`` (idempotent, safe under concurrency)."""
        parts = path.strip("/").split("/")[:-1]
        for i in range(1, len(parts) + 1):
            meta = self.data.joinpath(*parts[:i]) / "zarr.json"
            if not meta.exists():
                _write_json_atomic(meta, {"zarr_format": 3, "node_type": "group", "attributes": {}})

    def stage(self, final_path: str, attributes: dict[str, Any], cfg: StoreConfig) -> StagedGroup:
        return StagedGroup(self, final_path, attributes, cfg)

    def is_committed(self, group_path: str) -> bool:
        return (self.data / group_path / "zarr.json").exists()

    def has_array(self, path: str) -> bool:
        return (self.data / path / "zarr.json").exists()

    def open_array(self, path: str) -> zarr.Array:
        return zarr.open_array(store=LocalStore(self.data, read_only=True), path=path, mode="r")

    def committed_groups(self) -> list[str]:
        """Every committed array group: ``images|videos/<camera>/<scene>/<stem>-<key10>``."""
        return sorted(p.parent.relative_to(self.data).as_posix()
                      for kind in ("images", "videos") for p in (self.data / kind).glob("*/*/*/zarr.json"))

    def consolidate(self) -> None:
        """Rewrite the consolidated metadata of the root group (LocalStore writes each file atomically)."""
        with warnings.catch_warnings():
            # Known and documented: consolidated metadata is a zarr-python extension, not (yet) Zarr v3 spec.
            warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
            zarr.consolidate_metadata(LocalStore(self.data))

    def clean_staging(self, older_than_s: float = 0.0) -> int:
        """Remove abandoned staging directories (only call while holding the store lock). Returns how many."""
        removed = 0
        now = time.time()
        for entry in self.staging.iterdir() if self.staging.exists() else ():
            if now - entry.stat().st_mtime >= older_than_s:
                shutil.rmtree(entry, ignore_errors=True)
                removed += 1
        return removed
