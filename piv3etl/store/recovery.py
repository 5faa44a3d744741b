"""Tidy a store before a run writes to it: what an interrupted run left behind is committed or removed."""

from __future__ import annotations

from pathlib import Path

from piv3etl.store.manifest import Manifests
from piv3etl.store.zarr_store import ArrayStore


def prepare_store(store_root: str | Path, run_id: str) -> list[str]:
    """Open (or create) the store and tidy what an interrupted run left. Call while holding the store lock.

    Commits rows other runs left pending (their arrays were committed first) and removes abandoned staging data.
    Returns the ids of the runs whose rows were recovered.
    """
    store = ArrayStore.open(store_root)
    manifests = Manifests(Path(store_root) / "manifests")
    if any(run != run_id for run in manifests.pending_runs()):
        store.consolidate()  # the interrupted run's arrays are committed; make them visible before its rows
    recovered = manifests.recover(run_id)
    store.clean_staging()
    manifests.clean_temporaries()
    return recovered
