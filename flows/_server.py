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
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import urlsplit

from flows._env import environment_restored

# Every Prefect API client builds an SSL context from the whole CA bundle, whether its URL is http or https, and a
# worker builds two or three clients per task run. ``bench/orchestration_overhead.py`` (2026-12-21, three runs):
# one context 30 ms of CPU from the bundle, 0.55 ms from this file of one certificate; a worker's CPU per no-op
# task 99–143 ms against 49–63 ms. A plain-http API never checks a certificate, so it is given that file; an https
# API keeps its settings. The file's key was discarded: nothing can chain to it.
PLAIN_HTTP_CA = Path(__file__).with_name("plain-http-ca.pem")
_CERT_FILE = "PREFECT_API_SSL_CERT_FILE"


@contextlib.contextmanager
def prefect_api() -> Iterator[str]:
    """Yield the API URL the run reports to, starting a local temporary server (127.0.0.1) if none is set."""
    with prefect_api_starting() as ready:
        yield ready()


@contextlib.contextmanager
def prefect_api_starting() -> Iterator[Callable[[], str]]:
    """``prefect_api`` that does not wait for a temporary server to answer: it yields ``ready()``, which blocks
    until the API answers and returns its URL (at once for an API the user configured). The run's settings and
    environment already name the URL inside the block, so a local Dask cluster can start, and its workers import
    their modules, while the server starts: 1–3 s of a run that used to wait for one, then the other."""
    configured = configured_api_url()
    if configured:
        with _reporting_to(configured):
            yield lambda: configured
        return
    with _started_server() as server:
        try:
            with _reporting_to(server.url, keep_url=False):
                yield server.ready
        finally:
            if server.answered:
                _drain_prefect_services()


# Prefect starts its own temporary server with ``prefect.server.api.server.SubprocessASGIServer``, a class whose
# module imports Prefect's whole server (FastAPI, SQLAlchemy, its models): 3.3 s of CPU in this process here, for
# a server that runs in a child process, which imports all of it again. ``_started_server`` starts the same
# child (Prefect's app factory under uvicorn, in Prefect's ephemeral mode: no UI, only the services a temporary
# server runs) without that import.
_EPHEMERAL_ENV = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}

# The child serves on a socket this process binds and listens on before it starts the child: the URL is known,
# and the port ours, from the start (a free port probed, then bound by the child, could be taken in between), and
# a client that connects while the server is still importing waits in the socket's backlog instead of failing.
# ``uvicorn.Server.run(sockets=...)`` takes such a socket; uvicorn's ``--fd`` option would treat it as a Unix socket.
_SERVE_ON_INHERITED_SOCKET = """
import socket, sys
sys.path.insert(0, sys.argv[2])  # Prefect's own package, before the working directory
import uvicorn
config = uvicorn.Config("prefect.server.api.server:create_app", factory=True, log_level="error", lifespan="on")
uvicorn.Server(config).run(sockets=[socket.socket(fileno=int(sys.argv[1]))])
"""


class _StartingServer:
    """A temporary server's child process and the URL it serves; ``ready()`` waits for its first answer."""

    def __init__(self, proc: subprocess.Popen[bytes], url: str, deadline: float):
        self.proc, self.url, self.deadline = proc, url, deadline
        self.answered = False

    def ready(self) -> str:
        """The API URL once ``/api/health`` answers. Raises ``RuntimeError`` if the server exits first or does
        not answer by Prefect's ephemeral start-up timeout (``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS``)."""
        if not self.answered:
            _wait_until_healthy(self.proc, self.url, self.deadline)
            self.answered = True
        return self.url


@contextlib.contextmanager
def _started_server() -> Iterator[_StartingServer]:
    """A Prefect API server for this run on a free 127.0.0.1 port, started; stopped on exit. ``ready()`` on what
    it yields waits for its first answer."""
    import prefect
    from prefect.settings import get_current_settings

    settings = get_current_settings()
    env = {**os.environ, **settings.to_environment_variables(exclude_unset=True), **_EPHEMERAL_ENV}
    deadline = time.monotonic() + settings.server.ephemeral.startup_timeout_seconds
    with socket.create_server(("127.0.0.1", 0), backlog=128) as listening:
        url = f"http://127.0.0.1:{listening.getsockname()[1]}/api"
        fd = listening.fileno()
        command = _server_command(Path(prefect.__file__).parent.parent, fd)
        proc = subprocess.Popen(command, env=env, pass_fds=(fd,))
    # The child holds the socket now; this process's copy is closed, so a server that dies frees the port.
    try:
        yield _StartingServer(proc, url, deadline)
    finally:
        _stop(proc)


def _server_command(site_packages: Path, fd: int) -> list[str]:
    return [sys.executable, "-c", _SERVE_ON_INHERITED_SOCKET, str(fd), str(site_packages)]


def _wait_until_healthy(proc: subprocess.Popen[bytes], url: str, deadline: float) -> None:
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: never through a proxy
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the temporary Prefect server exited at start-up (exit code {proc.returncode})")
        if time.monotonic() >= deadline:
            raise RuntimeError(f"the temporary Prefect server did not answer at {url} in time")
        try:
            # The connection waits in the backlog until the server accepts it: the answer comes when it is up.
            with direct.open(f"{url}/health", timeout=max(0.1, min(5.0, deadline - time.monotonic()))) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.05)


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
