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


@contextlib.contextmanager
def prefect_api() -> Iterator[str | None]:
    """Yield the API URL the run reports to, starting a local temporary server (127.0.0.1) if none is set."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    configured = configured_api_url()
    if configured:
        os.environ["PREFECT_API_URL"] = configured
        # Also in this thread's settings: Prefect reads them from a context that a thread started after import
        # does not inherit, so a flow run from such a thread would otherwise start a temporary server.
        with temporary_settings({PREFECT_API_URL: configured}):
            yield configured
        return
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    server.start()
    os.environ["PREFECT_API_URL"] = server.api_url  # inherited by Dask worker processes spawned below
    try:
        with temporary_settings({PREFECT_API_URL: server.api_url}):
            yield server.api_url
    finally:
        _drain_prefect_services()
        os.environ.pop("PREFECT_API_URL", None)
        server.stop()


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
