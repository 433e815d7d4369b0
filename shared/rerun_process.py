"""Rerun viewer and server processes started from etpo (the ``rerun`` binary of rerun-sdk).

Three kinds, all the same binary with different flags:

* a native viewer (``--rerun spawn``): ``rerun --port P``, needs a display;
* a headless web viewer (``--rerun serve``): ``rerun --serve-web --bind B --port P
  --web-viewer-port W``, which is also a gRPC server on ``P`` that SDKs log to;
* a headless gRPC server that writes what it receives to a file:
  ``rerun --serve-grpc --bind B --port P --save FILE.rrd`` (one recording from many processes).

The venv's ``rerun`` script is a Python wrapper that does not forward signals, so the real
binary inside the ``rerun_cli`` package is started and stopped by PID. The CLI binds to
``0.0.0.0`` unless told otherwise; every function here binds to loopback by default.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from etpo.shared.errors import InputError
from etpo.shared.parent_death import die_with_parent

__all__ = [
    "LOOPBACK",
    "RerunProcess",
    "grpc_url",
    "is_rerun_server",
    "port_open",
    "reachable_host",
    "rerun_executable",
    "start_grpc_server",
    "start_native_viewer",
    "start_web_viewer",
    "web_viewer_url",
]

LOOPBACK = "127.0.0.1"
_WILDCARDS = ("0.0.0.0", "::", "")


def rerun_executable() -> str:
    """Path of the ``rerun`` binary shipped with rerun-sdk (else the first one on ``PATH``)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise InputError("the rerun binary was not found (install rerun-sdk in this environment)")
    return found


def reachable_host(bind: str) -> str:
    """The address a local client uses to reach a server bound to ``bind``."""
    return LOOPBACK if bind in _WILDCARDS else bind


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def grpc_url(host: str, port: int) -> str:
    """``rerun+http://HOST:PORT/proxy``, the URL SDKs and viewers connect to."""
    return f"rerun+http://{_url_host(host)}:{port}/proxy"


def web_viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """Browser URL of a web viewer that opens the gRPC stream on ``grpc_port`` of ``host``."""
    return f"http://{_url_host(host)}:{web_port}/?url={quote(grpc_url(host, grpc_port), safe='')}"


def port_open(host: str, port: int, timeout: float = 0.5) -> bool:
    """Whether something accepts TCP connections on ``host:port`` (a probe, nothing is sent)."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


#: A Rerun method an SDK calls to log; called with no message it logs nothing and answers status 0.
_PROBE_PATH = "/rerun.sdk_comms.v1alpha1.MessageProxyService/WriteMessages"


def is_rerun_server(host: str, port: int, timeout: float = 2.0) -> bool:
    """Whether ``host:port`` is a Rerun viewer or server, not just any open port.

    Makes the empty call ``WriteMessages`` (no message: nothing is logged) over gRPC-web, which
    Rerun's server also speaks on its gRPC port, and looks for ``grpc-status:0`` in the answer.
    Any other server (HTTP, another gRPC service, a silent socket) fails within ``timeout``.
    """
    request = (
        f"POST {_PROBE_PATH} HTTP/1.1\r\nHost: {_url_host(host)}:{port}\r\n"
        "Content-Type: application/grpc-web+proto\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    ).encode()
    answer = b""
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.sendall(request)
            while len(answer) < 65536 and (left := deadline - time.monotonic()) > 0:
                sock.settimeout(left)
                chunk = sock.recv(4096)
                if not chunk:
                    break
                answer += chunk
                if b"grpc-status:" in answer:
                    break
    except OSError:
        pass
    return answer.startswith(b"HTTP/1.1 200") and b"grpc-status:0" in answer


@dataclass
class RerunProcess:
    """A ``rerun`` process started by etpo.

    Attributes
    ----------
    popen : subprocess.Popen
    grpc_url : str
        Where SDKs log to and native viewers connect (``rerun+http://host:port/proxy``).
    web_url : str or None
        The browser URL, for a web viewer.
    """

    popen: subprocess.Popen[bytes]
    grpc_url: str
    web_url: str | None = None
    save: Path | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stop(self, timeout: float = 5.0, settle: float = 0.3) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout`` seconds; returns the exit code.

        A ``--save`` server writes messages as they arrive: it is stopped once its file has not
        grown for ``settle`` seconds (at most ``timeout``), so what the clients flushed is in it.
        The file has no footer (readers fall back to a full scan).
        """
        if self.save is not None and self.popen.poll() is None:
            _wait_until_stable(self.save, settle, timeout)
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=timeout)
        return self.popen.returncode


def _wait_until_stable(path: Path, settle: float, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    size, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        now_size = path.stat().st_size if path.exists() else -1
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since >= settle:
            return
        time.sleep(0.05)


def _start(
    args: list[str], *, host: str, port: int, detach: bool, timeout: float, tied: bool = False
) -> subprocess.Popen[bytes]:
    """Start ``rerun ARGS`` and wait until it listens on ``host:port``.

    Raises :class:`InputError` naming the reason if it exits first or does not listen in time.
    ``detach`` puts it in its own session: it outlives this process and ignores a Ctrl-C meant
    for it, like the viewer ``rr.spawn`` starts. ``tied`` makes it die with this process, even
    one killed with SIGKILL (:func:`~etpo.shared.parent_death.die_with_parent`).
    """
    env = dict(os.environ, RERUN_APP_ONLY="true")  # skips the first-run analytics banner
    popen = subprocess.Popen(
        [rerun_executable(), *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=detach,
        preexec_fn=die_with_parent if tied else None,
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if popen.poll() is not None:
            raise InputError(f"`rerun {' '.join(args)}` exited with code {popen.returncode} before listening")
        if port_open(host, port, timeout=0.2):
            # Someone else may hold the port and this process be about to fail on it: a short
            # grace period tells the two apart.
            time.sleep(0.2)
            if popen.poll() is None:
                return popen
            raise InputError(f"`rerun {' '.join(args)}` exited with code {popen.returncode} (port {port} taken)")
        time.sleep(0.05)
    popen.kill()
    popen.wait(timeout=5.0)
    raise InputError(f"`rerun {' '.join(args)}` did not listen on {host}:{port} within {timeout:g} s")


def start_grpc_server(
    port: int, *, bind: str = LOOPBACK, save: str | Path | None = None, detach: bool = False, timeout: float = 10.0
) -> RerunProcess:
    """A headless gRPC server; with ``save`` it streams everything it receives to that file."""
    args = ["--serve-grpc", "--bind", bind, "--port", str(port)]
    if save is not None:
        args += ["--save", str(save)]
    host = reachable_host(bind)
    popen = _start(args, host=host, port=port, detach=detach, timeout=timeout)
    return RerunProcess(popen, grpc_url(host, port), save=None if save is None else Path(save))


def start_web_viewer(
    port: int,
    web_port: int,
    *,
    bind: str = LOOPBACK,
    detach: bool = True,
    tied: bool = False,
    timeout: float = 10.0,
) -> RerunProcess:
    """A headless web viewer over HTTP on ``web_port`` with its gRPC server on ``port``.

    ``tied``: it dies with this process (the demo's viewer); otherwise it outlives it.
    """
    args = ["--serve-web", "--bind", bind, "--port", str(port), "--web-viewer-port", str(web_port)]
    host = reachable_host(bind)
    popen = _start(args, host=host, port=port, detach=detach, timeout=timeout, tied=tied)
    shown = socket.gethostname() if bind in _WILDCARDS else bind
    return RerunProcess(popen, grpc_url(host, port), web_viewer_url(shown, web_port, port))


def start_native_viewer(port: int, *, detach: bool = True, tied: bool = False, timeout: float = 15.0) -> RerunProcess:
    """A native viewer window listening on loopback ``port`` (needs a display); ``tied`` as for the web viewer."""
    args = ["--bind", LOOPBACK, "--port", str(port), "--memory-limit", "75%", "--expect-data-soon"]
    popen = _start(args, host=LOOPBACK, port=port, detach=detach, timeout=timeout, tied=tied)
    return RerunProcess(popen, grpc_url(LOOPBACK, port))
