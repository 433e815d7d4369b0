"""Test-wide settings and the fixtures several test modules share."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable, Iterator

import pytest
from service_procs import ServiceProcess, etpo_command

# Pins BLAS threads (etpo/__init__.py, the one place) before any test module loads numpy.
import etpo  # noqa: F401


@pytest.fixture
def procs() -> Iterator[Callable[..., ServiceProcess]]:
    """``start(name, *etpo_args)``; every process is stopped at teardown, whatever happened."""
    started: list[ServiceProcess] = []

    def start(name: str, *args: str) -> ServiceProcess:
        p = ServiceProcess(etpo_command(*args), name)
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.stop(timeout=10)


@pytest.fixture
def silent_endpoint() -> Iterator[str]:
    """``tcp/127.0.0.1:P`` of a listener that accepts every connection and never sends a byte; closed at the end."""
    server = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []

    def accept() -> None:
        with contextlib.suppress(OSError):  # the server closed at the end
            while True:
                held.append(server.accept()[0])

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield f"tcp/127.0.0.1:{server.getsockname()[1]}"
    server.close()
    for conn in held:
        conn.close()
    thread.join(5)
