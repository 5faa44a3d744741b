"""Discovery of a capture on object storage (``s3://bucket/capture``): list, then describe what is new.

One listing gives every object's key, size, modification time and etag. An object seen before with the same size,
time and etag is described from the store's discovery cache (``STORE/manifests/_discovery/<root hash>.json``, one
object, rewritten whole at each plan): a rerun over an unchanged capture reads no input bytes. A new or changed
object is streamed to a temporary file on this machine, hashed, sniffed exactly like a local file
(``discovery.describe_file``) and deleted. The cache is only a cache: deleting it costs one full read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from piv3etl.errors import InputError
from piv3etl.ingest.discovery import InputFile, describe_file
from piv3etl.store.location import Location

log = logging.getLogger(__name__)
CACHE_DIR = "_discovery"


def cache_object(store_manifests: Location, input_root: Location) -> Location:
    digest = hashlib.sha256(input_root.url.encode()).hexdigest()[:16]
    return store_manifests / CACHE_DIR / f"{digest}.json"


def read_cache(obj: Location) -> dict[str, dict[str, Any]]:
    try:
        return json.loads(obj.read_bytes()).get("files", {})
    except (FileNotFoundError, ValueError):
        return {}


def write_cache(obj: Location, root: Location, entries: dict[str, dict[str, Any]]) -> None:
    obj.write_bytes(json.dumps({"input_root": root.url, "files": entries}, default=str, sort_keys=True).encode())


def discover_objects(
    root: Location,
    *,
    exclude: list[Location] | None = None,
    cache: dict[str, dict[str, Any]] | None = None,
    max_pixels: int = 250_000_000,
    on_file: Callable[[InputFile], None] | None = None,
) -> tuple[list[InputFile], dict[str, dict[str, Any]]]:
    """Describe every object under ``root`` (see module doc). Returns the files and the updated cache."""
    excluded = [e.key.rstrip("/") + "/" for e in exclude or [] if e.bucket == root.bucket]
    cache = cache or {}
    found, new_cache = [], {}
    with tempfile.TemporaryDirectory(prefix="piv3etl-discover-") as tmp:
        for rel, meta in root.walk():
            if any(meta.key.startswith(e) for e in excluded) or rel.endswith("/"):
                continue
            seen = cache.get(rel)
            if seen and (seen["size"], seen["mtime_ns"], seen["etag"]) == (meta.size, meta.mtime_ns, meta.etag):
                item = _from_cache(seen["file"])
            else:
                local = Path(tmp) / rel
                local.parent.mkdir(parents=True, exist_ok=True)
                (root / rel).download(local)
                described = describe_file(Path(tmp), local, max_pixels=max_pixels)
                message = described.error_message
                if message:  # name the object, not this machine's temporary copy
                    message = message.replace(str(tmp), root.url)
                item = dataclasses.replace(
                    described, size_bytes=meta.size, mtime_ns=meta.mtime_ns, error_message=message
                )
                local.unlink()
            new_cache[rel] = {"size": meta.size, "mtime_ns": meta.mtime_ns, "etag": meta.etag, "file": item.to_dict()}
            found.append(item)
            if on_file:
                on_file(item)
    if not new_cache:  # most often a mistyped prefix: say so rather than ingest nothing
        raise InputError(f"{root}: no objects under this prefix; check the capture URL")
    return found, new_cache


def _from_cache(d: dict[str, Any]) -> InputFile:
    from datetime import datetime

    d = dict(d)
    if d.get("capture_time"):
        d["capture_time"] = datetime.fromisoformat(d["capture_time"])
    return InputFile.from_dict(d)
