"""Consumers name the manifest state they read: NVS training and evaluation, and exported patch pairs."""

from __future__ import annotations

import json
import shutil

import pyarrow.parquet as pq
import pytest

from piv3etl.config import IngestConfig, NVSConfig, RegisterConfig
from piv3etl.ingest.run import ingest_in_process
from piv3etl.nvs.evaluate import evaluate
from piv3etl.nvs.train import CONFIG, train
from piv3etl.register.pairs import PatchPairs, export_pairs
from piv3etl.register.run import register_in_process
from piv3etl.store.manifest import Manifests
from tests.conftest import SMALL_INGEST

pytestmark = pytest.mark.slow  # full ingests or real-corpus decoding: not in make test-fast

SMALL_NVS = {
    "image_size": 64,
    "base_channels": 8,
    "points": 16,
    "batch_size": 2,
    "short_side": 64,
    "held_out": 0.2,
    "vgg_weight": 0.0,
    "checkpoint_every": 2,
    "variant": "baseline",
}


def test_nvs_runs_record_and_keep_reading_the_versions_they_started_on(small_store, small_capture, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    m = Manifests(store / "manifests")
    started_on = m.versions()
    source = {"store": str(store)}
    summary = train(tmp_path / "run", source, NVSConfig.from_dict(SMALL_NVS), 2)
    assert summary["manifest_versions"] == started_on
    assert json.loads((tmp_path / "run" / CONFIG).read_text())["manifest_versions"] == started_on
    # The store moves on (a re-alignment commits new versions) ...
    ingest_in_process(
        small_capture,
        store,
        IngestConfig.from_dict({"align": {**SMALL_INGEST["align"], "offsets": {"set01": {"p20": 0.1}}}}),
    )
    assert m.versions() != started_on
    # ... a resumed run still reads what it started on, and its evaluation says which versions it scored.
    assert train(tmp_path / "run", source, NVSConfig.from_dict(SMALL_NVS), 4)["manifest_versions"] == started_on
    rows = evaluate([tmp_path / "run"], tmp_path / "eval")
    assert json.loads(rows[0]["manifest_versions"]) == started_on
    assert (
        json.loads(pq.read_table(tmp_path / "eval" / "eval.parquet").column("manifest_versions")[0].as_py())
        == started_on
    )


def test_exported_pairs_name_the_registration_version(small_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(small_store, store)
    register_in_process(store, RegisterConfig.from_dict({"pairs": [["zed", "canon"]]}))
    versions = Manifests(store / "manifests").versions()
    pairs = PatchPairs(store, "zed", "canon", patch=64, min_status="weak")
    assert pairs.manifest_versions == versions
    export_pairs(pairs, tmp_path / "pairs")
    lineage = json.loads((tmp_path / "pairs" / "lineage.json").read_text())
    assert lineage["manifest_versions"]["registration"] == versions["registration"] >= 1
