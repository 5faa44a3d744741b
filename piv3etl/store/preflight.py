"""Checks before a job touches a store: the endpoint answers, the bucket exists, the prefix is a store or empty.

One listing of the store's top level answers all three on S3 (a wrong endpoint, refused credentials or a missing
bucket fail it with a ``StorageAccessError`` that names the URL and the cause). Write permission shows at the first
write (the store's root metadata or its lease), with the same kind of message.
"""

from __future__ import annotations

from piv3etl.errors import StoreError
from piv3etl.store.location import Location

# What a piv3etl store's top level may hold: anything else means the prefix belongs to something else.
STORE_ENTRIES = frozenset(
    {
        "data.zarr",
        "manifests",
        "stats",
        "_lease.json",
        ".lock",
        ".staging",
        "report.html",
        "._lease.json.guard",
        "_migrate.json",
    }
)


def check_writable(root: Location) -> None:
    """Refuse, before anything is written, a prefix that holds something other than a piv3etl store."""
    dirs, files = root.list_dir()
    present = set(dirs) | set(files)
    if not present or "data.zarr" in present:
        return
    foreign = sorted(n for n in present if n not in STORE_ENTRIES and not n.startswith("."))
    if foreign:
        shown = ", ".join(foreign[:5]) + (" …" if len(foreign) > 5 else "")
        raise StoreError(
            f"{root}: holds {shown} but is not a piv3etl store (no data.zarr/); choose an empty "
            "prefix or an existing store for --store"
        )
