"""Exports to object storage (``OUT`` = ``s3://bucket/prefix``): the layout is written as usual into a local
mirror (``--cache-dir``; by default one folder per target under the user's cache), then the objects under the
target are made what the mirror holds, uploading only the files whose content changed.

Object storage has no rename, so the order is what keeps readers safe. Each layout has gate files, which name the
others — a nerfstudio folder's ``transforms.json``, LeRobot's ``meta/info.json``, a PIV3CAMS folder's
``export.json``. A gate whose part of the export changes is deleted first (readers see that part as absent, never
a gate naming files that are not there yet), the changed files are uploaded, the gates put back, files that are
no longer part of the export deleted, and ``piv3etl.json`` — with the SHA-256 of every file uploaded — written
last. A publish that stops part-way is completed by the next: files are compared with that list, and every gate
with what the bucket holds.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from piv3etl.export.folders import LINEAGE_FILE
from piv3etl.store.location import Location

GATES: dict[str, Callable[[str], bool]] = {
    "nerfstudio": lambda rel: rel.endswith("/transforms.json"),
    "lerobot": lambda rel: rel == "meta/info.json",
    "piv3cams": lambda rel: rel.endswith("/export.json"),
}


@dataclass
class Published:
    target: str
    uploaded: list[str] = field(default_factory=list)
    deleted: list[str] = field(default_factory=list)
    unchanged: int = 0


def default_cache_dir(target: Location) -> Path:
    """The local mirror of an export to ``target``: one per target URL under ``$XDG_CACHE_HOME/piv3etl``."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "piv3etl" / "exports" / hashlib.sha256(target.url.encode()).hexdigest()[:16]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _part(rel: str, layout: str) -> str:
    """The part of the export a file belongs to, which its gate covers: a set's folder, or all of LeRobot's."""
    if layout == "lerobot":
        return ""
    return rel.rsplit("/", 1)[0] if layout == "piv3cams" else rel.split("/", 1)[0]


def publish(mirror: Path, target: Location, layout: str, on_file: Callable[[int], None] | None = None) -> Published:
    """Make the objects under ``target`` what ``mirror`` holds (see the module doc)."""
    is_gate = GATES[layout]
    lineage_obj = target / LINEAGE_FILE
    before = json.loads(lineage_obj.read_text()) if lineage_obj.exists() else {}
    uploaded_before: dict[str, str] = before.get("files", {})
    local = {
        p.relative_to(mirror).as_posix(): p
        for p in sorted(mirror.rglob("*"))
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(mirror).parts)
    }
    local.pop(LINEAGE_FILE, None)
    hashes = {rel: _sha256(path) for rel, path in local.items()}
    changed = {rel for rel, h in hashes.items() if uploaded_before.get(rel) != h}
    changed |= {rel for rel in hashes if is_gate(rel) and not (target / rel).exists()}  # a gate a stop left out
    stale = sorted(set(uploaded_before) - set(hashes))
    touched = {_part(rel, layout) for rel in changed | set(stale)}
    gates = sorted(rel for rel in hashes if is_gate(rel) and _part(rel, layout) in touched)
    result = Published(target.url, unchanged=len(hashes) - len(changed))
    for rel in [*gates, *(r for r in stale if is_gate(r))]:  # first: readers see the part as absent meanwhile
        (target / rel).unlink()
    done = 0
    for rel in sorted(changed - set(gates)):
        (target / rel).upload(local[rel])
        result.uploaded.append(rel)
        done += 1
        if on_file:
            on_file(done)
    for rel in gates:
        (target / rel).upload(local[rel])
        if rel in changed:
            result.uploaded.append(rel)
    for rel in stale:
        (target / rel).unlink()
        result.deleted.append(rel)
    lineage = json.loads((mirror / LINEAGE_FILE).read_text()) if (mirror / LINEAGE_FILE).is_file() else {}
    lineage_obj.write_text(json.dumps({**lineage, "files": dict(sorted(hashes.items()))}, indent=1) + "\n")
    return result
