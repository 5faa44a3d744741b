"""Checksums of stored arrays, computed from the objects in the store (what ``verify`` re-reads).

Two forms exist because stores of both ages are still read: one hash over every object's bytes
(``stored_bytes``, older stores) and a hash over per-object digests (``stored_files``), which a writer can take
shard by shard as it writes.
"""

from __future__ import annotations

import hashlib
import os

from piv3etl.store.location import Location, as_location


def _array_objects(array: Location | os.PathLike[str]) -> list[tuple[str, Location]]:
    """The stored objects of one array (chunks and shards; not its ``zarr.json``), by relative name, sorted."""
    array = as_location(array)
    return [
        (rel, array / rel)
        for rel, _ in array.walk()
        if rel != "zarr.json" and not rel.startswith(".") and "/." not in rel
    ]


def _object_digest(obj: Location) -> str:
    h = hashlib.sha256()
    for block in obj.iter_chunks():
        h.update(block)
    return h.hexdigest()


def stored_sha256(array: Location) -> str:
    """sha256 over an array's stored objects (relative name and bytes, in sorted order): ``checksum_of =
    stored_bytes``, what stores written before ``stored_files`` carry; verify still checks it."""
    h = hashlib.sha256()
    for rel, obj in _array_objects(array):
        h.update(rel.encode() + b"\0")
        for block in obj.iter_chunks():
            h.update(block)
    return h.hexdigest()


def stored_files_sha256(array: Location) -> str:
    """sha256 of the lines ``<relative name> <sha256 of the object>`` of an array's stored objects, sorted by
    name (``checksum_of = stored_files``), read back from the store (what ``verify`` does)."""
    return digest_lines({rel: _object_digest(obj) for rel, obj in _array_objects(array)})


def digest_lines(digests: dict[str, str]) -> str:
    """Unlike one hash over all bytes, per-object digests can be taken while the array is written (shard by
    shard, in parallel, by whichever thread writes it) — no second read of what was just written."""
    lines = "".join(f"{name} {digests[name]}\n" for name in sorted(digests))
    return hashlib.sha256(lines.encode()).hexdigest()
