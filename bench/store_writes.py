"""Writing a photo's stored objects to a local disk: through the page cache (zarr's ``LocalStore``) vs ``O_DIRECT``
(``piv3etl.store.direct_io.DirectLocalStore``, the store's local backend), same bytes, same run.

    python bench/store_writes.py [--files 8] [--rounds 3] [--dir DIR] [--small]

Each raw of ``bench/raw_ingest.py``'s inputs is developed once and its mosaic and image encoded once, in memory,
into the shards the store writes (the store's own shard encoder and codecs). Then only the writes are timed: every
file's shards written to a fresh group through one store, then each shard fsynced as a commit fsyncs it (a commit
also fsyncs the group's directories, which this leaves out for both stores), alternating the two stores for
``--rounds`` rounds. CPU is user + system of this process (the kernel's copy into the page cache
is system time of the writing thread); wall time includes the fsync, which waits for the device either way.
``--dir`` picks the file system (default: the system's temporary directory). ``--small`` is a smoke run (two
1/10-size raws, one round), not a figure.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from piv3etl.allocator import keep_freed_memory  # noqa: E402  (after the path above)

keep_freed_memory()  # the workers' allocator settings, as `piv3etl ingest --serial` applies them


def encoded_shards(files: list[Path]) -> list[dict[str, bytes]]:
    """Per file: stored key (array/shard) → the bytes the store writes for it."""
    import rawpy
    from _stored_bytes import in_memory_array

    from piv3etl.config import IngestConfig
    from piv3etl.decode.raw import develop_params, postprocess_kwargs
    from piv3etl.store.shards import write_shard

    cfg = IngestConfig()
    kw = postprocess_kwargs(develop_params(cfg.raw))
    out = []
    for f in files:
        with rawpy.imread(str(f)) as raw:
            arrays = {"mosaic": raw.raw_image_visible.copy(), "image": raw.postprocess(**kw)}
        objects: dict[str, bytes] = {}
        for name, arr in arrays.items():
            stored: dict[str, Any] = {}
            write_shard(in_memory_array(arr, cfg.store, stored), (0,) * arr.ndim, arr)
            objects |= {f"{name}/{k}": v.to_bytes() for k, v in stored.items() if not k.endswith("zarr.json")}
        out.append(objects)
    return out


def write_round(store_cls: type, root: Path, photos: list[dict[str, bytes]], tag: str) -> tuple[float, float]:
    """(CPU s, wall s) of writing every photo's objects into a group of its own, each group fsynced."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    store = store_cls(root)
    buffers = [
        {k: default_buffer_prototype().buffer.from_bytes(aligned(v)) for k, v in objects.items()} for objects in photos
    ]
    cpu, wall = time.process_time(), time.perf_counter()
    for i, objects in enumerate(buffers):
        group = f"{tag}/{i}"
        for key, value in objects.items():
            sync(store.set(f"{group}/{key}", value))
        for key in objects:
            fd = os.open(root / group / key, os.O_RDONLY)
            os.fsync(fd)
            os.close(fd)
    return time.process_time() - cpu, time.perf_counter() - wall


def aligned(data: bytes) -> memoryview:
    """The shard as the shard encoder hands it to the store (aligned memory), for both stores alike."""
    from piv3etl.store.direct_io import aligned_join

    return aligned_join([data])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "piv3etl-bench-raw")
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()), help="where the objects are written")
    ap.add_argument("--small", action="store_true", help="smoke mode: two 1/10-size raws, one round")
    args = ap.parse_args()
    if args.small:
        args.files, args.rounds = 2, 1

    from raw_ingest import make_inputs
    from zarr.storage import LocalStore

    from piv3etl.store.direct_io import HAS_O_DIRECT, DirectLocalStore

    inputs = args.workdir / ("inputs-store-writes-small" if args.small else "inputs")  # the latter raw_ingest.py's
    files = make_inputs(inputs, args.files, small=args.small)
    photos = encoded_shards(files)
    mb = sum(len(v) for p in photos for v in p.values()) / len(photos) / 1e6
    print(f"{len(files)} raws, {mb:.1f} MB of shards per photo, written under {args.dir}")
    if not HAS_O_DIRECT:
        print("no O_DIRECT on this platform: both stores write through the page cache")
    stores = {"page cache (zarr's LocalStore)": LocalStore, "O_DIRECT (DirectLocalStore)": DirectLocalStore}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in stores}
    with tempfile.TemporaryDirectory(prefix="piv3etl-bench-writes-", dir=args.dir) as scratch:
        for r in range(args.rounds):
            for name, cls in stores.items():
                times[name].append(write_round(cls, Path(scratch), photos, f"r{r}-{cls.__name__}"))
    n = len(photos)
    print(f"\n{'store':34s} {'CPU s per photo, each round':>30s} {'wall s per photo, each round':>30s}")
    for name, rounds in times.items():
        cpu = " ".join(f"{c / n:.3f}" for c, _ in rounds)
        wall = " ".join(f"{w / n:.3f}" for _, w in rounds)
        print(f"{name:34s} {cpu:>30s} {wall:>30s}")
    (buffered, direct) = (sum(c for c, _ in v) for v in times.values())
    (buffered_w, direct_w) = (sum(w for _, w in v) for v in times.values())
    print(f"\nO_DIRECT vs the page cache, all rounds: CPU {direct / buffered:.2f}×, wall {direct_w / buffered_w:.2f}×")


if __name__ == "__main__":
    main()
