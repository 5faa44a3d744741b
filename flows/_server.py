"""One Prefect API for a whole run: the flow process and every Dask worker report to the same server.

Without an API URL each *process* would start its own temporary server (5–12 s each, and task runs scattered
over several throw-away databases). A URL the user set — ``PREFECT_API_URL`` in the environment or in the active
Prefect profile (``prefect config set PREFECT_API_URL=…``) — is used as it is, and exported to the environment so
that local Dask worker processes report to the same server (workers on other hosts need it in their own
environment or profile: see docs/operations.md, "Scaling out").
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

from flows._env import environment_restored
from piv3etl.loopback import free_loopback_port

# Every Prefect API client builds an SSL context from the whole CA bundle, whether its URL is http or https, and a
# worker builds two or three clients per task run. ``bench/orchestration_overhead.py`` (2026-12-21, three runs):
# one context 30 ms of CPU from the bundle, 0.55 ms from this file of one certificate; a worker's CPU per no-op
# task 99–143 ms against 49–63 ms. A plain-http API never checks a certificate, so it is given that file; an https
# API keeps its settings. The file's key was discarded: nothing can chain to it.
PLAIN_HTTP_CA = Path(__file__).with_name("plain-http-ca.pem")
_CERT_FILE = "PREFECT_API_SSL_CERT_FILE"


@contextlib.contextmanager
def prefect_api() -> Iterator[str | None]:
    """Yield the API URL the run reports to, starting a local temporary server (127.0.0.1) if none is set."""
    configured = configured_api_url()
    if configured:
        with _reporting_to(configured):
            yield configured
        return
    with temporary_server() as url:
        try:
            with _reporting_to(url, keep_url=False):
                yield url
        finally:
            _drain_prefect_services()


# Prefect starts its own temporary server with ``prefect.server.api.server.SubprocessASGIServer``, a class whose
# module imports Prefect's whole server (FastAPI, SQLAlchemy, its models): 3.3 s of CPU in this process here, for
# a server that runs in a child process, which imports all of it again. ``temporary_server`` starts the same
# child (Prefect's app factory under uvicorn, in Prefect's ephemeral mode: no UI, only the services a temporary
# server runs) without that import.
_EPHEMERAL_ENV = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}
_START_ATTEMPTS = 3  # another process can take the free port between our probe and the server's bind


@contextlib.contextmanager
def temporary_server() -> Iterator[str]:
    """A Prefect API server for this run on a free 127.0.0.1 port; yields its API URL once ``/api/health``
    answers, and stops it on exit. Raises ``RuntimeError`` if it does not come up within Prefect's ephemeral
    start-up timeout (``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS``)."""
    import prefect
    from prefect.settings import get_current_settings

    settings = get_current_settings()
    env = {**os.environ, **settings.to_environment_variables(exclude_unset=True), **_EPHEMERAL_ENV}
    deadline = time.monotonic() + settings.server.ephemeral.startup_timeout_seconds
    for _ in range(_START_ATTEMPTS):
        port = free_loopback_port()
        url = f"http://127.0.0.1:{port}/api"
        proc = subprocess.Popen(_server_command(Path(prefect.__file__).parent.parent, port), env=env)
        try:
            healthy = _wait_until_healthy(proc, url, deadline)
        except BaseException:  # interrupted while waiting: the child must not outlive us
            _stop(proc)
            raise
        if healthy:
            break
        _stop(proc)
        if time.monotonic() >= deadline:
            raise RuntimeError(f"the temporary Prefect server did not answer at {url} in time")
    else:
        raise RuntimeError(f"the temporary Prefect server exited at start-up {_START_ATTEMPTS} times")
    try:
        yield url
    finally:
        _stop(proc)


def _server_command(site_packages: Path, port: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "uvicorn",
        "--app-dir",
        str(site_packages),
        "--factory",
        "prefect.server.api.server:create_app",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        "error",
        "--lifespan",
        "on",
    ]


def _wait_until_healthy(proc: subprocess.Popen[bytes], url: str, deadline: float) -> bool:
    """True once the server answers; False if it exited (a port taken meanwhile) or the deadline passed."""
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: never through a proxy
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            with direct.open(f"{url}/health", timeout=2) as response:
                if response.status == 200:
                    return True
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.1)
    return False


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def _reporting_to(url: str, keep_url: bool = True) -> Iterator[None]:
    """Prefect's settings for a run against ``url``: in this thread, and in the environment, which local Dask
    worker processes inherit. Also in this thread's settings: Prefect reads them from a context that a thread
    started after import does not inherit, so a flow run from such a thread would otherwise start a temporary
    server. A plain-http URL gets ``PLAIN_HTTP_CA``; the environment is restored afterwards (``PREFECT_API_URL``
    stays when ``keep_url``)."""
    from prefect.settings import PREFECT_API_SSL_CERT_FILE, PREFECT_API_URL, temporary_settings

    settings: dict = {PREFECT_API_URL: url}
    env = {"PREFECT_API_URL": url}
    if urlsplit(url).scheme == "http":
        settings[PREFECT_API_SSL_CERT_FILE] = env[_CERT_FILE] = str(PLAIN_HTTP_CA)
    with environment_restored(name for name in env if not (keep_url and name == "PREFECT_API_URL")):
        os.environ.update(env)
        with temporary_settings(settings):
            yield


def configured_api_url() -> str | None:
    """``PREFECT_API_URL`` from the environment, else from the active Prefect profile (None if neither)."""
    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    from prefect.settings import get_current_settings

    url = get_current_settings().api.url
    return str(url) if url else None


def _drain_prefect_services() -> None:
    """Send queued logs and events while the server is still up (else the process hangs retrying at exit)."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for service in (APILogWorker, EventsWorker):
        with contextlib.suppress(Exception):
            service.drain_all(timeout=10)
