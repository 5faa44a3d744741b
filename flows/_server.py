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
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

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
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    server.start()
    try:
        with _reporting_to(server.api_url, keep_url=False):
            yield server.api_url
    finally:
        _drain_prefect_services()
        server.stop()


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
    before = {name: os.environ.get(name) for name in env}
    os.environ.update(env)
    try:
        with temporary_settings(settings):
            yield
    finally:
        for name, value in before.items():
            if keep_url and name == "PREFECT_API_URL":
                continue
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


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
