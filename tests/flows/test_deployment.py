"""A scheduled deployment served against a real Prefect server: registered with its schedule, scheduled runs
exist, a triggered run executes through the served deployment and its result is in the store."""

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from piv3etl.store.manifest import Manifests
from tests.flows.prefect_api import flow_runs_of_deployment

pytestmark = [pytest.mark.flow, pytest.mark.slow]
PIV3ETL = str(Path(sys.executable).parent / "piv3etl")


def _api(coro_fn):
    from prefect.client.orchestration import get_client

    async def go():
        async with get_client() as client:
            return await coro_fn(client)

    return asyncio.run(go())


def _wait(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(1.0)
    raise AssertionError(f"timed out waiting for {what}")


def _tiny_nvs_run(tmp_path):
    """An NVS run trained for 3 steps on a generated RGB-D folder (what the evaluation deployment re-scores)."""
    from piv3etl.config import NVSConfig
    from piv3etl.nvs.train import train
    from piv3etl.sample.rgbd import write_rgbd_sequence

    folder = write_rgbd_sequence(tmp_path / "rgbd", frames=8, size=(64, 48))
    cfg = NVSConfig(image_size=32, base_channels=8, points=16, batch_size=4, short_side=32, vgg_weight=0.0)
    return Path(train(tmp_path / "nvs-run", {"rgbd": [str(folder)]}, cfg, 3)["run"])


def test_served_deployment_has_schedule_and_runs_on_demand(prefect_api_url, sample_copy, tmp_path):
    capture, truth = sample_copy
    store = tmp_path / "store"
    nvs_run = _tiny_nvs_run(tmp_path)
    # The runner looks for due runs every 10 s by default; every second here, so that the three triggered runs
    # below do not each wait up to 10 s to be picked up.
    env = {**os.environ, "PREFECT_API_URL": prefect_api_url, "PREFECT_RUNNER_POLL_FREQUENCY": "1"}
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen(
        [
            PIV3ETL,
            "serve",
            str(capture),
            "--store",
            str(store),
            "--cron",
            "0 2 * * *",
            "--workers",
            "1",
            "--name",
            "test-nightly",
            "--nvs-runs",
            str(nvs_run),
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        wanted = {"test-nightly", "test-nightly-stats", "test-nightly-nvs-eval"}

        def registered():  # serve registers its deployments one after another
            deps = {d.name: d for d in _api(lambda c: c.read_deployments())}
            return deps if wanted <= set(deps) else None

        deployments = _wait(registered, 90, "the three deployments to be registered")
        dep = deployments["test-nightly"]
        crons = [s.schedule.cron for s in dep.schedules]
        assert crons == ["0 2 * * *"] and dep.parameters["store"] == str(store.resolve())
        stats = deployments["test-nightly-stats"]
        assert [s.schedule.cron for s in stats.schedules] == ["0 4 * * *"]
        assert stats.parameters["store"] == str(store.resolve())
        nvs = deployments["test-nightly-nvs-eval"]
        assert [s.schedule.cron for s in nvs.schedules] == ["0 6 * * 0"]
        assert nvs.parameters["runs"] == [str(nvs_run.resolve())]

        def scheduled():
            return [r for r in flow_runs_of_deployment(dep.id) if r.state and r.state.is_scheduled()]

        assert _wait(scheduled, 60, "scheduled runs"), "upcoming nightly runs exist"

        from prefect.deployments import run_deployment

        triggered = run_deployment(name=f"piv3etl-ingest-job/{dep.name}", timeout=0)

        def finished():
            run = _api(lambda c: c.read_flow_run(triggered.id))
            return run if run.state and run.state.is_final() else None

        run = _wait(finished, 300, "the triggered run to finish")
        assert run.state.is_completed(), (run.state, (tmp_path / "serve.log").read_text()[-3000:])
        # The statistics deployment, triggered, reads the store the ingest wrote.
        triggered = run_deployment(
            name=f"piv3etl-stats-job/{stats.name}",
            timeout=0,
            parameters={"config": {"plots": False, "detect": {"enabled": False}}},
        )
        run = _wait(finished, 300, "the triggered statistics run to finish")
        assert run.state.is_completed(), (run.state, (tmp_path / "serve.log").read_text()[-3000:])
        # The NVS evaluation deployment scores the run on the store's ZED recording (held-out pairs).
        triggered = run_deployment(name=f"piv3etl-nvs-eval/{nvs.name}", timeout=0)
        run = _wait(finished, 300, "the triggered NVS evaluation to finish")
        assert run.state.is_completed(), (run.state, (tmp_path / "serve.log").read_text()[-3000:])
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    images = Manifests(store / "manifests").read("images")
    assert images.num_rows == truth["counts"]["images"]
    from piv3etl.stats.summary import read_summary

    assert {r["media"]: r["scenes"] for r in read_summary(store, "summary").to_pylist()}["image"] > 0
    import pyarrow.parquet as pq

    rows = pq.read_table(store / "nvs-eval" / "eval.parquet").to_pylist()
    assert rows[0]["dataset"] == "store:store" and rows[0]["pairs"] > 0


def test_serve_without_a_server_is_a_usage_error(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    res = subprocess.run(
        [PIV3ETL, "serve", str(tmp_path), "--store", str(tmp_path / "s")],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "PREFECT_API_URL" in res.stderr
