"""The real Prefect flow on real Dask, reporting to a real Prefect server on 127.0.0.1."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from piv3etl.store.lock import StoreLock
from piv3etl.store.manifest import Manifests
from tests.flows.prefect_api import flow_run_and_tasks
from tests.ground_truth import assert_store_matches_truth
from tests.services import dask_cluster

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")


def _poll(predicate, timeout=30.0):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(0.5)


def _store_fingerprint(store):
    m = Manifests(store / "manifests")
    images = sorted(
        (r["source_path"], r["cache_key"], tuple(r["flags"]), r["array"]) for r in m.read("images").to_pylist()
    )
    arrays = sorted((r["path"], r["sha256"]) for r in m.read("arrays").to_pylist())
    failures = sorted((r["path"], r["error_type"], r["stage"]) for r in m.read("failures").to_pylist())
    return images, arrays, failures


def test_flow_on_local_cluster_matches_truth_and_reports_to_the_server(prefect_api_url, sample_copy, tmp_path):
    from flows.ingest import ingest_on_dask
    from piv3etl.config import IngestConfig

    capture, truth = sample_copy
    store = tmp_path / "store"
    config = IngestConfig.from_dict({"align": {"min_clip_s": None, "max_clip_s": None}})
    summary = ingest_on_dask(capture, store, workers=2, config=config)
    assert summary["counts"]["groups"] == truth["counts"]["images"] + truth["counts"]["videos"]
    assert summary["counts"]["sets_aligned"] == len(truth["videos"])
    assert_store_matches_truth(store, truth, aligned=True)

    def completed():
        flow, tasks = flow_run_and_tasks(summary["run_id"])
        mine = [t for t in tasks if t.state and t.state.is_completed()]
        groups = [t for t in mine if t.name.startswith("ingest-")]
        sets = [t for t in mine if t.name.startswith("align-")]
        return (
            flow
            and flow.state.is_completed()
            and len(groups) == summary["counts"]["groups"]
            and len(sets) == len(truth["videos"])
        )

    assert _poll(completed), "flow run, one task per scene×camera group and one per video set on the server"


@pytest.fixture(scope="module")
def local_fingerprint(prefect_api_url, sample_capture, tmp_path_factory):
    """What a plain local run (1 worker) writes for the sample capture: the reference for the cluster tests."""
    from flows.ingest import ingest_on_dask

    capture, _ = sample_capture
    store = tmp_path_factory.mktemp("local-reference") / "store"
    ingest_on_dask(capture, store, workers=1)
    return _store_fingerprint(store)


def test_flow_joins_a_real_dask_scheduler_with_identical_results(local_fingerprint, sample_copy, tmp_path):
    from flows.ingest import ingest_on_dask

    capture, truth = sample_copy
    remote = tmp_path / "remote"
    (tmp_path / "dask").mkdir()
    with dask_cluster(tmp_path / "dask", n_workers=2) as address:
        summary = ingest_on_dask(capture, remote, dask_address=address)
    assert summary["counts"]["images_written"] == truth["counts"]["images"]
    assert _store_fingerprint(remote) == local_fingerprint
    runs = Manifests(remote / "manifests").read("runs").to_pylist()
    assert runs[0]["dask_address"] == address and runs[0]["workers"] is None


def test_cli_exit_codes(prefect_api_url, sample_copy, tmp_path):
    capture, truth = sample_copy
    store = tmp_path / "store"
    # The CLI's own logging defaults, not the test session's.
    env = {k: v for k, v in os.environ.items() if k not in ("DASK_LOGGING__DISTRIBUTED", "PREFECT_LOGGING_LEVEL")}
    env["PREFECT_API_URL"] = prefect_api_url

    def run(*args):
        return subprocess.run([PIV3ETL, *args], capture_output=True, text=True, env=env, timeout=600)

    first = run("ingest", str(capture), "--store", str(store), "--workers", "2")
    assert first.returncode == 3, first.stderr
    assert "Canon_000090.CR2" in first.stderr and "EmptyInputError" in first.stderr
    assert "Traceback" not in first.stderr and "Traceback" not in first.stdout

    good_only = tmp_path / "good"
    (good_only / "Canon").mkdir(parents=True)
    for item in truth["images"][:2]:
        src = capture / item["source_path"]
        (good_only / "Canon" / src.name).write_bytes(src.read_bytes())
    ok = run("ingest", str(good_only), "--store", str(tmp_path / "store2"), "--serial")
    assert ok.returncode == 0, ok.stderr
    assert "Dask dashboard" not in ok.stderr + ok.stdout, "--serial starts no cluster"

    with StoreLock(store, "someone-else"):
        locked = run("ingest", str(capture), "--store", str(store))
    assert locked.returncode == 4 and "someone-else" in locked.stderr

    usage = run("ingest", str(tmp_path / "does-not-exist"), "--store", str(store))
    assert usage.returncode == 2

    verified = run("verify", str(store))
    assert verified.returncode == 0 and "store OK" in verified.stdout

    queried = run(
        "sql",
        str(store),
        "SELECT camera, count(*) AS n FROM images GROUP BY camera ORDER BY camera",
        "--format",
        "json",
    )
    assert queried.returncode == 0, queried.stderr
    assert json.loads(queried.stdout) == [
        {"camera": "canon", "n": 6},
        {"camera": "p20", "n": 7},
        {"camera": "zed", "n": truth["counts"]["stereo_pairs"]},
    ]


def test_a_worker_killed_mid_run_does_not_change_the_result(local_fingerprint, sample_copy, tmp_path):
    import threading

    from flows.ingest import ingest_on_dask
    from tests.services import kill_a_busy_worker

    capture, truth = sample_copy
    store = tmp_path / "store"
    (tmp_path / "dask").mkdir()
    with dask_cluster(tmp_path / "dask", n_workers=2) as address:
        outcome = {}
        runner = threading.Thread(target=lambda: outcome.update(ingest_on_dask(capture, store, dask_address=address)))
        runner.start()
        kill_a_busy_worker(address, timeout=60)
        runner.join(600)
    assert outcome.get("status"), "the run finished"
    assert _store_fingerprint(store) == local_fingerprint


def test_a_rerun_with_nothing_to_do_starts_no_cluster_and_is_recorded(
    small_capture, small_store, tmp_path, monkeypatch
):
    """Issue 18: an unchanged rerun is planned first and, with nothing due, runs without a Prefect server or a
    Dask cluster; it is still a run in the store's ``runs`` table. A new file takes the cluster path again."""
    import shutil

    import flows.ingest as ingest_module
    from piv3etl.config import IngestConfig
    from tests.conftest import SMALL_INGEST
    from tests.helpers import tiny_dng

    capture, store = tmp_path / "capture", tmp_path / "store"
    shutil.copytree(small_capture, capture)
    shutil.copytree(small_store, store)
    import piv3etl.ingest.run as run_module

    started, plans = [], []
    monkeypatch.setattr(ingest_module, "run_on_dask", lambda *args, **kwargs: started.append(args) or {})
    plan_run = run_module.plan_run
    monkeypatch.setattr(run_module, "plan_run", lambda *a, **k: plans.append(a) or plan_run(*a, **k))
    runs = Manifests(store / "manifests").read("runs").num_rows
    config = IngestConfig.from_dict(SMALL_INGEST)
    summary = ingest_module.ingest_on_dask(capture, store, config=config, workers=2)
    assert not started, "a Prefect server and a Dask cluster were started for a run with nothing to do"
    assert len(plans) == 1, "the run was planned more than once"
    assert summary["counts"]["units"] == 0 and summary["counts"]["skipped_done"] > 0, summary["counts"]
    assert Manifests(store / "manifests").read("runs").num_rows == runs + 1
    # The command line's way in checks before it imports Prefect at all.
    check = (
        "import sys; from piv3etl.config import IngestConfig; from piv3etl.orchestration import ingest_on_dask; "
        f"s = ingest_on_dask(sys.argv[1], sys.argv[2], config=IngestConfig.from_dict({SMALL_INGEST!r})); "
        "assert s['counts']['units'] == 0, s; assert 'prefect' not in sys.modules, 'prefect was imported'"
    )
    res = subprocess.run(
        [sys.executable, "-c", check, str(capture), str(store)], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert Manifests(store / "manifests").read("runs").num_rows == runs + 2
    tiny_dng(capture / "IMAGE_DATA" / "RAW" / "Canon" / "Canon_000050.dng")
    ingest_module.ingest_on_dask(capture, store, config=config, workers=2)
    assert len(started) == 1, "a new file is work: the run goes to the cluster"


def test_with_no_api_configured_a_run_reports_to_its_own_temporary_server(small_capture, small_store, tmp_path):
    """What a user gets with nothing configured: the run starts a temporary Prefect server on 127.0.0.1 for itself
    and its Dask workers, and stops it (the rest of the suite shares one server through ``PREFECT_API_URL``)."""
    import shutil

    from tests.helpers import tiny_dng

    capture, store = tmp_path / "capture", tmp_path / "store"
    shutil.copytree(small_capture, capture)
    shutil.copytree(small_store, store)
    tiny_dng(capture / "IMAGE_DATA" / "RAW" / "Canon" / "Canon_000050.dng")  # one new input: a unit is due
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PREFECT_HOME"] = str(tmp_path / "prefect-home")  # an empty home: nothing configured, no database yet
    res = subprocess.run(
        [PIV3ETL, "ingest", str(store), str(capture), "--workers", "1", "--no-clip-limits"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert res.returncode in (0, 3), res.stderr[-3000:]
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    images = Manifests(store / "manifests").read("images").to_pylist()
    assert any(r["source_path"].endswith("Canon_000050.dng") for r in images)
    assert (tmp_path / "prefect-home" / "prefect.db").exists(), "the temporary server kept its database here"
