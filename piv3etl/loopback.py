"""Ports on this machine's loopback interface, for the services a run or a test starts beside itself."""

from __future__ import annotations

import socket

LOOPBACK = "127.0.0.1"


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on at the moment of the call.

    The kernel picks it (bind to port 0), so two callers at once get different ports. The socket is closed before
    the port is returned, so another process may take it before the caller's service binds it: whoever starts a
    service on it must be ready to start again on a new port, or bind the socket itself and hand it to the service,
    as ``flows._server`` does for its Prefect server.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        return int(sock.getsockname()[1])
