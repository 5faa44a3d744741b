"""The registration flow on a real Dask scheduler reporting to a real Prefect server: the same rows as the serial
run, one task per scene × camera pair, a rerun registers nothing; the CLI runs the flow by default."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from piv3etl.config import RegisterConfig
from piv3etl.register.homography import corners_error
from piv3etl.register.run import register_in_process
from piv3etl.store.manifest import Manifests
from tests.flows.prefect_api import flow_run_and_tasks
from tests.known_store import registration_store
from tests.services import dask_cluster

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")
PAIRS = RegisterConfig(pairs=(("zed", "canon"), ("canon", "zed")))


def _rows(root: Path) -> dict[tuple, dict]:
    rows = Manifests(root / "manifests").read("registration").to_pylist()
    return {(r["scene"], r["camera_from"], r["camera_to"]): r for r in rows}


def test_flow_on_dask_equals_the_serial_run(prefect_api_url, tmp_path):
    from flows.register import register_on_dask

    root, serial = tmp_path / "store", tmp_path / "serial"
    H_true, _ = registration_store(root)
    shutil.copytree(root, serial)
    (tmp_path / "dask").mkdir()
    with dask_cluster(tmp_path / "dask", n_workers=2) as address:
        summary = register_on_dask(root, config=PAIRS, dask_address=address)
    assert (summary["pairs"], summary.get("ok", 0), summary.get("failed", 0)) == (4, 2, 2), summary
    expected = register_in_process(serial, PAIRS)
    assert {k: v for k, v in summary.items() if k != "run_id"} == {k: v for k, v in expected.items() if k != "run_id"}
    flow_rows, serial_rows = _rows(root), _rows(serial)
    assert flow_rows.keys() == serial_rows.keys() and len(flow_rows) == 4
    for key, row in flow_rows.items():
        other = serial_rows[key]
        assert (row["status"], row["inliers"], row["register_key"]) == (
            other["status"],
            other["inliers"],
            other["register_key"],
        )
        if row["homography"] is not None:
            assert np.allclose(row["homography"], other["homography"], rtol=1e-9, atol=1e-9)
    H = np.reshape(flow_rows[("000001", "zed", "canon")]["homography"], (3, 3))
    assert corners_error(H, H_true, 360, 360).max() < 0.5
    inverse = np.reshape(flow_rows[("000001", "canon", "zed")]["homography"], (3, 3))
    assert corners_error(inverse, np.linalg.inv(H_true), 1024, 1024).max() < 1.0  # the other direction

    def task_names() -> list[str]:
        return sorted(t.name for t in flow_run_and_tasks(summary["run_id"])[1] if t.name.startswith("register-"))

    expected = {f"register-{src}-{dst}-{scene}" for scene in ("000001", "000002") for src, dst in PAIRS.pairs}
    deadline = time.monotonic() + 180  # task states reach the server asynchronously: later on a loaded machine
    while not expected <= set(names := task_names()) and time.monotonic() < deadline:
        time.sleep(2)
    assert expected <= set(names), ("one task per scene × camera pair, visible on the server", names)

    cli = subprocess.run(
        [PIV3ETL, "register", str(root), "--pair", "zed:canon", "--pair", "canon:zed", "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert cli.returncode == 0 and "skipped_done" in cli.stdout, cli.stdout + cli.stderr
    assert _rows(root) == flow_rows, "a rerun registers nothing"
