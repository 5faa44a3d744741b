"""Start and stop real services on 127.0.0.1 for tests: a Prefect API server and a Dask scheduler + workers."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from piv3etl.loopback import free_loopback_port

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]


def _stop(proc: subprocess.Popen, timeout: float = 20) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@contextlib.contextmanager
def _service(
    name: str, cmd: list[str], env: dict, log_path: Path, health_url: str, timeout: float, cwd: Path | None = None
) -> Iterator[None]:
    """Start ``cmd``, wait until ``health_url`` answers 200, yield; stop it by PID afterwards."""
    log = open(log_path, "wb")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=cwd)
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited early: {log_path.read_text()[-2000:]}")
            try:
                with urllib.request.urlopen(health_url, timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name} did not become healthy in time")
            time.sleep(0.3)
        yield
    finally:
        _stop(proc)
        log.close()


@contextlib.contextmanager
def prefect_server(home: Path, timeout: float = 120) -> Iterator[str]:
    """``prefect server start`` on a free loopback port; yields the API URL once /api/health answers."""
    port = free_loopback_port()
    env = {
        **os.environ,
        "PREFECT_HOME": str(home),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_UI_ENABLED": "false",
    }
    env.pop("PREFECT_API_URL", None)
    url = f"http://127.0.0.1:{port}/api"
    with _service(
        "prefect server",
        [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env,
        home / "server.log",
        f"{url}/health",
        timeout,
    ):
        yield url


@contextlib.contextmanager
def dask_cluster(workdir: Path, n_workers: int = 2, timeout: float = 60) -> Iterator[str]:
    """``dask scheduler`` + ``n_workers`` × ``dask worker`` (1 thread each) on loopback; yields the address.
    Each worker runs in its own folder ``workdir/w<i>`` with its own ``TMPDIR`` (``workdir/w<i>/tmp``), as on
    hosts of their own."""
    port = free_loopback_port()
    address = f"tcp://127.0.0.1:{port}"
    # Workers are started as docs/operations.md tells users to: with the repository's Dask worker config.
    env = {**os.environ, "DASK_CONFIG": str(REPO / "infra" / "dask")}
    procs = [
        subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            cwd=workdir,
        )
    ]
    try:
        for i in range(n_workers):
            home = workdir / f"w{i}"
            (home / "tmp").mkdir(parents=True, exist_ok=True)
            with open(home / "worker.log", "ab") as log:  # kept in the test's folder: what the worker said
                procs.append(
                    subprocess.Popen(
                        [
                            str(BIN / "dask"),
                            "worker",
                            address,
                            "--nthreads",
                            "1",
                            "--nworkers",
                            "1",
                            "--no-dashboard",
                            "--name",
                            f"w{i}",
                            "--local-directory",
                            str(home),
                        ],
                        env={**env, "TMPDIR": str(home / "tmp")},
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        cwd=home,
                    )
                )
        from distributed import Client

        deadline = time.monotonic() + timeout
        while True:
            try:
                with Client(address, timeout=5) as client:
                    if len(client.scheduler_info()["workers"]) >= n_workers:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"dask cluster at {address} did not get {n_workers} workers in time")
            time.sleep(0.5)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)


@contextlib.contextmanager
def moto_server(home: Path, timeout: float = 60) -> Iterator[str]:
    """moto's S3 server (a real HTTP S3 API, conditional writes enforced) on a free loopback port; yields its
    endpoint URL once it answers. Requests can be recorded (``/moto-api/recorder``) to count what a run sends."""
    port = free_loopback_port()
    url = f"http://127.0.0.1:{port}"
    with _service(
        "moto_server",
        [str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
        {**os.environ, "MOTO_ENABLE_RECORDING": "True"},
        home / "moto.log",
        f"{url}/moto-api/",
        timeout,
        cwd=home,
    ):
        yield url


def kill_a_busy_worker(address: str, timeout: float = 120) -> int:
    """SIGKILL a Dask worker process of the scheduler at ``address`` while it runs a task; returns its pid."""
    import signal

    from distributed import Client

    with Client(address) as client:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            busy = [w for w, keys in client.processing().items() if keys]
            if busy:
                pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                return pid
            time.sleep(0.5)
    raise AssertionError("no worker ever started a task")
