"""The array half of the output store: ``STORE/data.zarr`` (Zarr v3).

No rename: object storage has none. A group of arrays is written straight at its final path, which carries the
unit's cache key, so that path never holds other content. Its own ``zarr.json`` is written last (after every
chunk, fsynced on a local disk): a group without it is incomplete. Arrays become *visible* only through the Delta
commit of the ``arrays`` rows that name them, so readers never see a half-written group; a crash leaves at most an
unreferenced group, which the next run rewrites at the same path (same key) or ``piv3etl maintain`` removes after
the grace period. The same protocol runs on a local directory and on S3 (``piv3etl.store.location``).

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

import asyncio
import hashlib
import json
import logging
import os
import threading
import warnings
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
from zarr.storage import WrapperStore

from piv3etl import __version__
from piv3etl.config import StoreConfig
from piv3etl.errors import StoreError, StoreLayoutError
from piv3etl.hashing import sha256_array
from piv3etl.store.checksums import digest_lines
from piv3etl.store.chunking import ARRAY_CONFIG, array_codecs, array_layout, frame_layout
from piv3etl.store.location import Location, as_location
from piv3etl.store.shards import write_shard

log = logging.getLogger(__name__)

LAYOUT_VERSION = 1
DATA_DIR = "data.zarr"
STAGING_DIR = ".staging"  # written by releases before 0.3 (rename commits); removed when found
MANIFEST_DIR = "manifests"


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


Window = tuple[int, int, int, int]  # (y0, y1, x0, x1) in pixels, end-exclusive


def read_window(arr: Any, frame: int | None = None, window: Window | None = None) -> np.ndarray:
    """Pixels of one frame of a (T, H, W, …) array (``frame``), or of an (H, W, …) image (``frame=None``), cut to
    ``window``: zarr reads only the chunks the window touches."""
    index: tuple[int | slice, ...] = () if frame is None else (frame,)
    if window is not None:
        y0, y1, x0, x1 = window
        index += (slice(y0, y1), slice(x0, x1))
    return np.asarray(arr[index] if index else arr[...])


# What the staging store answers when zarr asks about the group or one of its ancestors (see RecordingStore.get).
_GROUP_METADATA = json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}).encode()


class RecordingStore(WrapperStore[Any]):
    """A zarr store for writing the arrays of one group (``group``): it notes the sha256 and size of every object
    written through it (not ``zarr.json``) — the array checksums and sizes of the ``arrays`` manifest, with no
    read-back (on S3 that would be a GET of every object just PUT); only the size under the prefixes in
    ``sized_only``, arrays whose checksum is of their values — and drops the metadata zarr writes for the
    group itself and its parents: the group's ``zarr.json`` marks it complete, so only ``commit`` writes it.

    The group belongs to the writer while it is staged, so the store answers zarr's own checks from what it knows
    instead of asking the backend: ``existing`` is what one listing of the group found when staging began (what a
    crashed earlier attempt left). On S3 that is two requests per array (its metadata and its shard) instead of
    about nineteen (zarr's existence checks of every ancestor, its clearing of the array's prefix and its read of
    the shard it is about to write, each a HEAD plus a LIST through s3fs)."""

    def __init__(self, store: Any, group: str, existing: Iterable[str] = ()):
        super().__init__(store)
        self.group = group.strip("/") + "/"
        self.written: dict[str, tuple[int, str]] = {}
        self.sized_only: set[str] = set()
        self._existing = {self.group + rel for rel in existing}
        self._lock = threading.Lock()

    def _is_group_metadata(self, key: str) -> bool:
        return key.endswith("zarr.json") and self.group.startswith(key[: -len("zarr.json")])

    async def get(self, key: str, prototype: Any, byte_range: Any = None) -> Any:
        if self._is_group_metadata(key):
            # zarr reads each ancestor's metadata before creating an array, to refuse an array inside an array.
            # The ancestors are piv3etl's groups by the layout, and commit() writes their metadata.
            return prototype.buffer.from_bytes(_GROUP_METADATA)
        if key.startswith(self.group) and key not in self._existing:
            # zarr reads a shard before it writes into it, even a whole one: nothing is there unless this store
            # wrote it or the listing found it.
            return None
        return await self._store.get(key, prototype, byte_range)

    async def set_if_not_exists(self, key: str, value: Any) -> None:
        if not self._is_group_metadata(key):  # zarr writes parents this way
            await self._store.set_if_not_exists(key, value)

    async def set(self, key: str, value: Any) -> None:
        if self._is_group_metadata(key):
            return  # the group's own or a parent's metadata
        if not key.endswith("zarr.json"):
            view = value.as_numpy_array()
            if any(key.startswith(prefix) for prefix in self.sized_only):
                digest = ""  # the array's checksum is its values' (StagedGroup.write): a second hash would be unused
            else:
                # In a thread (hashlib releases the GIL): zarr's event loop keeps other writes going meanwhile.
                digest = await asyncio.to_thread(lambda: hashlib.sha256(view).hexdigest())
            with self._lock:
                self.written[key] = (int(view.nbytes), digest)
        await self._store.set(key, value)
        with self._lock:
            self._existing.add(key)

    async def delete(self, key: str) -> None:
        with self._lock:
            self.written.pop(key, None)
            there = key in self._existing or not key.startswith(self.group)
            self._existing.discard(key)
        if there:  # a resize deletes every shard past the new end, most of them never written
            await self._store.delete(key)

    async def delete_dir(self, prefix: str) -> None:
        """zarr clears an array's prefix before it creates the array (``overwrite=True``): inside the group,
        delete what is known to be there (usually nothing) rather than list the prefix again."""
        prefix = prefix.strip("/") + "/"
        if not prefix.startswith(self.group):
            await self._store.delete_dir(prefix)
            return
        with self._lock:
            stale = sorted(k for k in self._existing if k.startswith(prefix))
        for key in stale:
            await self.delete(key)

    def under(self, prefix: str) -> dict[str, tuple[int, str]]:
        prefix = prefix.rstrip("/") + "/"
        with self._lock:
            return {k[len(prefix) :]: v for k, v in self.written.items() if k.startswith(prefix)}


class StagedGroup:
    """A group being written at its final path (see module doc); ``commit()`` writes its ``zarr.json`` last."""

    def __init__(self, store: ArrayStore, final_path: str, attributes: dict[str, Any], cfg: StoreConfig):
        self._store = store
        self.final_path = final_path.strip("/")
        self._cfg = cfg
        self._attributes = attributes
        # A group written before (a run that died before its rows were committed) is rewritten: first its marker
        # goes, so a crash in between leaves an incomplete group, never a complete-looking mix. One listing finds
        # what such a run left; each array's leftovers go when the array is created again.
        group = store.data / self.final_path
        existing = [rel for rel, _ in group.walk()]
        if "zarr.json" in existing:
            (group / "zarr.json").unlink()
            existing.remove("zarr.json")
        self._zarr = RecordingStore(store.zarr_store(direct=cfg.direct_writes), self.final_path, existing)
        self._written: list[tuple[str, ArrayInfo]] = []

    def _array_path(self, name: str) -> str:
        return f"{self.final_path}/{name}"

    def write(
        self, name: str, data: np.ndarray, *, kind: str, dims: tuple[str, ...], attributes: dict[str, Any] | None = None
    ) -> ArrayInfo:
        """Write one whole array (shard-aligned by construction: the whole image in one call)."""
        if len(dims) != data.ndim:
            raise ValueError(f"{name}: {len(dims)} dimension names for a {data.ndim}-d array")
        codecs = array_codecs(data.dtype, data.shape, self._cfg)  # the manifest describes it, below
        layout = array_layout(data.shape, data.dtype, self._cfg, codecs)
        arr = zarr.create_array(
            store=self._zarr,
            name=self._array_path(name),
            **layout,
            dimension_names=dims,
            overwrite=True,
            attributes={"kind": kind, **(attributes or {})},
        )
        if not codecs.lossy:
            self._zarr.sized_only.add(self._array_path(name) + "/")
        write_shard(arr, (0,) * data.ndim, data)
        objects = self._zarr.under(self._array_path(name))
        info = ArrayInfo(
            path=self._array_path(name),
            kind=kind,
            dtype=str(data.dtype),
            shape=list(data.shape),
            chunks=list(layout["chunks"]),
            shards=list(layout["shards"]) if layout["shards"] else None,
            codec=codecs.describe(),
            sha256=digest_lines({k: d for k, (_, d) in objects.items()}) if codecs.lossy else sha256_array(data),
            nbytes=int(data.nbytes),
            stored_bytes=sum(n for n, _ in objects.values()),
            lossy=codecs.lossy,
            checksum_of="stored_files" if codecs.lossy else "values",
        )
        self._record(name, info)
        return info

    def stream(
        self,
        name: str,
        frame_shape: tuple[int, ...],
        *,
        kind: str,
        dims: tuple[str, ...],
        frames_per_shard: int,
        attributes: dict[str, Any] | None = None,
        writer: ThreadPoolExecutor | None = None,
        **options: Any,
    ) -> FrameStream:
        """An array that grows along axis 0 one frame at a time (see ``FrameStream`` for ``options``)."""
        return FrameStream(
            self,
            name,
            frame_shape,
            kind=kind,
            dims=dims,
            frames_per_shard=frames_per_shard,
            attributes=attributes,
            writer=writer,
            **options,
        )

    def _record(self, name: str, info: ArrayInfo) -> None:
        self._written.append((name, info))

    def commit(self) -> list[ArrayInfo]:
        """Make the group complete: flush its objects (local disk), then write its ``zarr.json``. The arrays stay
        invisible to readers until the rows naming them are committed."""
        self._store.ensure_parent_groups(self.final_path)
        group = self._store.data / self.final_path
        if self._cfg.fsync and group.is_local:
            _fsync_files([group.path / rel for rel in self._zarr.under(self.final_path)])
        meta = {"zarr_format": 3, "node_type": "group", "attributes": self._attributes}
        (group / "zarr.json").write_bytes(json.dumps(meta, indent=2).encode())
        return [info for _, info in self._written]

    def abort(self) -> None:
        """Remove what was written (best effort: what stays behind is an incomplete, unreferenced group)."""
        try:
            (self._store.data / self.final_path).remove_tree()
        except OSError as exc:
            log.warning("could not remove the incomplete group %s: %s", self.final_path, exc)

    def __enter__(self) -> StagedGroup:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is not None:
            self.abort()


def _fsync_files(paths: list[Any]) -> None:
    dirs = set()
    for p in paths:
        try:
            fd = os.open(p, os.O_RDONLY)
        except FileNotFoundError:
            continue  # an object deleted by a resize
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        dirs.add(os.path.dirname(p))
    for d in dirs:
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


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

    def __init__(
        self,
        staged: StagedGroup,
        name: str,
        frame_shape: tuple[int, ...],
        *,
        kind: str,
        dims: tuple[str, ...],
        frames_per_shard: int,
        attributes: dict[str, Any] | None,
        writer: ThreadPoolExecutor | None,
        dtype: Any = np.uint8,
        in_flight: int = 2,
        expected_frames: int | None = None,
    ):
        if len(dims) != len(frame_shape) + 1:
            raise ValueError(f"{name}: {len(dims)} dimension names for {len(frame_shape) + 1}-d frames")
        self._staged, self.name, self.kind = staged, name, kind
        self.frame_shape, self.dims, self.dtype = tuple(frame_shape), dims, np.dtype(dtype)
        self.frames_per_shard = max(1, frames_per_shard)
        spatial_chunks, spatial_shards = frame_layout(self.frame_shape, self.dtype, staged._cfg)
        self.chunks = (1, *spatial_chunks)
        self.shards = (self.frames_per_shard, *(spatial_shards or self.frame_shape))
        self._codecs = array_codecs(self.dtype, self.frame_shape, staged._cfg)
        self._attributes = {"kind": kind, **(attributes or {})}
        self._array: zarr.Array[Any] | None = None
        self._capacity = max(self.frames_per_shard, expected_frames or 0)
        self._in_flight_max = max(1, in_flight) if writer is not None else 1
        self._buffers = [np.empty((self.frames_per_shard, *self.frame_shape), self.dtype)]
        self._pending: list[Future[None]] = []
        self._fill = 0  # frames in the current buffer
        self._count = 0
        self._writer = writer

    def slot(self) -> np.ndarray:
        """The place of the next frame (write it, then ``append(slot)``); valid until the next ``slot()``."""
        return self._buffers[0][self._fill]

    def append(self, frame: np.ndarray) -> None:
        if frame.shape != self.frame_shape or frame.dtype != self.dtype:
            raise ValueError(
                f"{self.name}: frame {self._count} is {frame.dtype}{frame.shape}, "
                f"expected {self.dtype}{self.frame_shape}"
            )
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
                store=self._staged._zarr,
                name=self._staged._array_path(self.name),
                shape=(self._capacity, *self.frame_shape),
                dtype=self.dtype,
                chunks=self.chunks,
                shards=self.shards,
                **self._codecs.kwargs,
                fill_value=0,
                dimension_names=self.dims,
                attributes=self._attributes,
                config=ARRAY_CONFIG,
                overwrite=True,
            )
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
        """Write one time shard (in the writer thread, overlapping the decoding of the next shard); the store
        hashes its objects as they are written."""
        assert self._array is not None  # created by _ensure_array before any shard is written
        write_shard(self._array, (start, *(0,) * len(self.frame_shape)), block)

    def close(self) -> ArrayInfo:
        """Write the last (partial) shard and describe the array. A stream with no frame writes nothing."""
        self._flush()
        self._drain()
        if self._array is None:
            raise ValueError(f"{self.name}: no frames were appended")
        if self._capacity != self._count:
            self._array.resize((self._count, *self.frame_shape))  # drops the unused shards
        objects = self._staged._zarr.under(self._staged._array_path(self.name))
        info = ArrayInfo(
            path=f"{self._staged.final_path}/{self.name}",
            kind=self.kind,
            dtype=str(self.dtype),
            shape=[self._count, *self.frame_shape],
            chunks=list(self.chunks),
            shards=list(self.shards),
            codec=self._codecs.describe(),
            sha256=digest_lines({k: d for k, (_, d) in objects.items()}),
            nbytes=self._count * int(np.prod(self.frame_shape)) * self.dtype.itemsize,
            stored_bytes=sum(n for n, _ in objects.values()),
            lossy=self._codecs.lossy,
            checksum_of="stored_files",
        )
        self._staged._record(self.name, info)
        return info

    @property
    def count(self) -> int:
        return self._count


@dataclass(frozen=True)
class GroupInfo:
    """One array group found in the store: complete (its ``zarr.json`` is there) or not, and its newest write."""

    path: str
    complete: bool
    newest_mtime_ns: int


class ArrayStore:
    """``STORE/data.zarr`` on a local disk or S3 (``piv3etl.store.location``)."""

    def __init__(self, root: str | os.PathLike[str] | Location):
        self.root = as_location(root)
        self.data = self.root / DATA_DIR
        self._stores: dict[tuple[int, bool, bool], Any] = {}  # (pid, read_only, direct)
        self._parents_seen: set[str] = set()

    def __getstate__(self) -> dict[str, Any]:
        return {"root": self.root}

    def __setstate__(self, state: dict[str, Any]) -> None:
        ArrayStore.__init__(self, state["root"])

    def zarr_store(self, *, read_only: bool = False, direct: bool = True) -> Any:
        """The zarr store of data.zarr, one per process (clients do not survive a fork); ``direct``: large objects
        on a local disk written with O_DIRECT (``StoreConfig.direct_writes``)."""
        ident = (os.getpid(), read_only, direct)
        store = self._stores.get(ident)
        if store is None:
            store = self._stores[ident] = self.data.zarr_store(read_only=read_only, direct=direct)
        return store

    @classmethod
    def open(cls, root: str | os.PathLike[str] | Location, *, create: bool = True) -> ArrayStore:
        store = cls(root)
        meta = store.data / "zarr.json"
        if not meta.exists():
            if not create:
                raise StoreError(f"{store.root}: no piv3etl store here (missing {DATA_DIR}/zarr.json); run ingest")
            root_meta = {
                "zarr_format": 3,
                "node_type": "group",
                "attributes": {
                    "piv3etl_layout": LAYOUT_VERSION,
                    "created_by": f"piv3etl {__version__}",
                    "layout_schema": f"zarr_layout.v{LAYOUT_VERSION}.json",
                },
            }
            meta.create(json.dumps(root_meta, indent=2).encode())  # two first runs at once: one root, same content
        store.check_layout()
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
            parent = "/".join(parts[:i])
            # Intermediate groups are never removed (maintain removes array groups, not their parents).
            if parent in self._parents_seen:
                continue
            meta = self.data / parent / "zarr.json"
            if not meta.exists():
                meta.create(_GROUP_METADATA)
            self._parents_seen.add(parent)

    def stage(self, final_path: str, attributes: dict[str, Any], cfg: StoreConfig) -> StagedGroup:
        return StagedGroup(self, final_path, attributes, cfg)

    def is_committed(self, group_path: str) -> bool:
        """Whether the group is complete (its ``zarr.json`` written last is there)."""
        return (self.data / group_path / "zarr.json").exists()

    def has_array(self, path: str) -> bool:
        return (self.data / path / "zarr.json").exists()

    def open_array(self, path: str) -> zarr.Array[Any]:
        return zarr.open_array(store=self.zarr_store(read_only=True), path=path, mode="r")

    def groups(self) -> list[GroupInfo]:
        """Every array group under ``images|videos/<camera>/<scene>/<stem>-<key10>``, complete or not (one
        listing of the bucket prefix on S3)."""
        found: dict[str, list[Any]] = {}
        for kind in ("images", "videos"):
            for rel, meta in (self.data / kind).walk():
                parts = rel.split("/")
                if len(parts) < 4:
                    continue
                path = "/".join([kind, *parts[:3]])
                entry = found.setdefault(path, [False, 0])
                entry[0] |= len(parts) == 4 and parts[3] == "zarr.json"
                entry[1] = max(entry[1], meta.mtime_ns)
        return [GroupInfo(p, c, m) for p, (c, m) in sorted(found.items())]

    def committed_groups(self) -> list[str]:
        """Every complete array group: ``images|videos/<camera>/<scene>/<stem>-<key10>``."""
        return [g.path for g in self.groups() if g.complete]

    def consolidate(self) -> None:
        """Rewrite the consolidated metadata of the root group (a local-store convenience: on S3 it would read
        every group's metadata each run, so readers there open arrays by the paths the manifests give)."""
        if not self.root.is_local:
            return
        with warnings.catch_warnings():
            # Known and documented: consolidated metadata is a zarr-python extension, not (yet) Zarr v3 spec.
            warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
            # An incomplete group (no zarr.json yet: being written, or left by a killed run) is skipped.
            warnings.filterwarnings("ignore", message="Object at .* is not recognized as a component")
            zarr.consolidate_metadata(self.zarr_store())

    def clean_staging(self) -> int:
        """Remove the ``.staging/`` folder of releases that committed by rename (only under the store lease)."""
        return (self.root / STAGING_DIR).remove_tree() if self.root.is_local else 0

    def remove_group(self, path: str) -> int:
        return (self.data / path).remove_tree()
