"""Test-wide settings and the fixtures several test modules share."""

from __future__ import annotations

# Pins BLAS threads (etpo/__init__.py, the one place) before any module here loads numpy:
# fault_lab below imports numpy, so etpo comes first, in a block of its own.
import etpo  # noqa: F401

# isort: split

import contextlib
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fault_lab import Lab
from service_procs import ServiceProcess, etpo_command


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
    # close() alone does not wake a thread blocked in accept() (Linux): each teardown waited the 5 s join.
    with contextlib.suppress(OSError):
        server.shutdown(socket.SHUT_RDWR)
    server.close()
    for conn in held:
        conn.close()
    thread.join(5)


#: The shipped cascaded-tanks record (a real laboratory record; its README gives source and licence).
TANKS_RECORD_NAME = "estimation.csv"


@pytest.fixture(scope="session")
def tanks(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``etpo fit`` of the real record (input band 1 V) and its design: (plant file, design file),
    made once per test session."""
    from etpo.cli import main as etpo_main
    from etpo.resources import example_record

    record = example_record("cascaded_tanks") / TANKS_RECORD_NAME
    d = tmp_path_factory.mktemp("tanks")
    plant = d / "tanks.toml"
    assert etpo_main(["fit", str(record), "-o", str(plant), "--input-band", "1.0"]) == 0
    assert etpo_main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1", "-o", str(d / "design.toml")]) == 0
    return plant, d / "design.toml"


@pytest.fixture
def tune_record(tanks: tuple[Path, Path]) -> list[str]:
    """``etpo tune`` of the ``tanks`` design on the shipped record with its plant file, send-on-delta only,
    quiet: the command line the tune tests add their accuracy and outputs to."""
    from etpo.resources import example_record

    plant, design = tanks
    record = example_record("cascaded_tanks") / TANKS_RECORD_NAME
    return ["tune", str(design), "--replay", str(record), "--plant-file", str(plant), "--laws", "absolute", "--quiet"]


@pytest.fixture
def lab(tmp_path: Path, design: Any) -> Iterator[Lab]:
    """A fault lab (tests/fault_lab.py) in ``tmp_path`` with the requesting module's ``design`` saved as
    ``design.toml``; closed after the test (a module with a lab of its own defines ``lab`` itself)."""
    from etpo.shared.design_file import save_design

    save_design(design, tmp_path / "design.toml")
    lab = Lab(tmp_path)
    try:
        yield lab
    finally:
        lab.close()
