"""``piv3etl.loopback``: the one place that picks a port for a service started beside a run or a test."""

from __future__ import annotations

import socket

from piv3etl.loopback import LOOPBACK, free_loopback_port


def test_the_port_is_free_for_a_listener_on_loopback():
    port = free_loopback_port()
    assert 1024 <= port <= 65535
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as listener:
        listener.bind((LOOPBACK, port))  # raises if anything still held it
        listener.listen()
        with socket.create_connection((LOOPBACK, port), timeout=5) as client:
            assert client.getpeername() == (LOOPBACK, port)


def test_a_port_in_use_is_not_handed_out():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind((LOOPBACK, 0))
        held.listen()
        taken = held.getsockname()[1]
        assert all(free_loopback_port() != taken for _ in range(50))
