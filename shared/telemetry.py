"""Live telemetry to Rerun from the sensor and the observer, never in the way of control.

Both services take ``--rerun MODE [ARG]``:

``off`` (default)
    nothing is logged, rerun is not even imported.
``spawn [PORT]``
    start a native viewer on loopback ``PORT`` (default 9876) unless one already listens there,
    and log to it. Needs a display; without one telemetry reports itself degraded, once.
``connect URL``
    log over gRPC to a viewer or a ``rerun --serve-grpc`` server, on this host or another
    (``rerun+http://HOST:PORT/proxy``; ``HOST:PORT`` is accepted too).
``save FILE.rrd``
    write this process's data to ``FILE.rrd`` (merge the files of a run with
    :func:`etpo.shared.telemetry_read.merge_recordings`).
``serve [PORT]``
    start a headless web viewer (gRPC on ``PORT``, HTTP on ``--rerun-web-port``, default 9090),
    bound to ``--rerun-bind`` (default 127.0.0.1), unless one already listens there, and log to
    it. The second service of a run that says ``serve`` finds the first one's server and joins it.

Every process of a run uses the application id ``"etpo"`` and the recording id
:func:`recording_id_for` ``(run_id)``, so sensor and observer data land in one recording.

The control path only ever enqueues (``put_nowait`` on a bounded queue, plus a copy of the
arrays). A background thread owns the Rerun recording stream: it opens the sink, batches what
accumulated into one ``send_columns`` per entity, and flushes with a timeout. If the queue is
full, the viewer cannot be reached, or a flush fails, data is dropped and one line
``telemetry degraded: ...`` goes to stderr, once; the caller never waits and never sees an error
(misuse, such as arrays of the wrong shape, still raises ``ValueError`` in the caller).
"""

from __future__ import annotations

import argparse
import atexit
import ipaddress
import os
import queue
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.event_law import Event
from etpo.shared.rerun_process import (
    LOOPBACK,
    RerunProcess,
    grpc_url,
    is_rerun_server,
    port_open,
    start_native_viewer,
    start_web_viewer,
)
from etpo.shared.telemetry_layout import (
    TIMELINE,
    WARNING_STATUSES,
    EntityPaths,
    build_blueprint,
    entity_paths,
    series_styles,
)

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_GRPC_PORT",
    "DEFAULT_WEB_PORT",
    "MODES",
    "NullTelemetry",
    "RerunTarget",
    "Telemetry",
    "add_rerun_arguments",
    "open_telemetry",
    "parse_rerun_target",
    "recording_id_for",
    "telemetry_from_args",
]

APPLICATION_ID = "etpo"
MODES = ("off", "spawn", "connect", "save", "serve")
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090

#: Fixed namespace: the recording id of a run id is the same in every process and on every host.
_RECORDING_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "https://github.com/etpo/recording")

_USAGE = "--rerun takes off | spawn [PORT] | connect URL | save FILE.rrd | serve [PORT]"
#: Rerun's gRPC client and SDK log connection trouble themselves, several lines per failure;
#: telemetry reports it once as "degraded" instead. A RUST_LOG set by the user wins.
_RERUN_LOG_FILTER = "warn,re_grpc_client=off,re_sdk=off"


@dataclass(frozen=True)
class RerunTarget:
    """Where telemetry goes: a validated ``--rerun`` value.

    Attributes
    ----------
    mode : {"off", "spawn", "connect", "save", "serve"}
    url : str or None
        gRPC URL for ``connect``.
    path : Path or None
        Output file for ``save``.
    port : int
        gRPC port for ``spawn`` and ``serve``.
    web_port : int
        HTTP port of the web viewer for ``serve``.
    bind : str
        Address the ``serve`` web viewer and its gRPC server bind to.
    """

    mode: str
    url: str | None = None
    path: Path | None = None
    port: int = DEFAULT_GRPC_PORT
    web_port: int = DEFAULT_WEB_PORT
    bind: str = LOOPBACK

    def describe(self) -> str:
        """One line for logs: where this process's telemetry goes."""
        if self.mode == "connect":
            return f"rerun: logging to {self.url}"
        if self.mode == "save":
            return f"rerun: saving to {self.path}"
        if self.mode == "spawn":
            return f"rerun: native viewer on 127.0.0.1:{self.port}"
        if self.mode == "serve":
            return f"rerun: web viewer on {self.bind}:{self.web_port} (gRPC {self.port})"
        return "rerun: off"


def _port(text: str, what: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 < port < 65536:
        raise InputError(f"{what} must be a port number 1-65535, got {text!r}")
    return port


#: Ports Rerun's URL parser treats as the scheme's default and replaces with 9876 (measured on
#: rerun-sdk 0.41: rerun+http://h:80/proxy and rerun+https://h:443/proxy both log to h:9876).
_DROPPED_PORTS = {"rerun+http": 80, "rerun+https": 443, "rerun": 443}
#: Below this, binding needs root; 80 under http would also be replaced by Rerun.
_FIRST_UNPRIVILEGED = 1024


def _normalise_url(text: str) -> str:
    """A gRPC URL from ``rerun+http(s)://HOST:PORT/proxy``, ``HOST:PORT`` or ``PORT``."""
    if "://" not in text:
        host, sep, port = text.rpartition(":")
        if not sep:
            host, port = LOOPBACK, text
        return _normalise_url(grpc_url(host.strip("[]") or LOOPBACK, _port(port, "--rerun connect PORT")))
    parts = urlsplit(text)
    if parts.scheme in ("http", "https"):
        raise InputError(f"--rerun connect takes the gRPC URL rerun+http://HOST:PORT/proxy, not a web page ({text!r})")
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https"):
        raise InputError(f"--rerun connect: URL scheme must be rerun+http or rerun+https, got {text!r}")
    try:
        url_port = parts.port
    except ValueError:  # out of range or not a number
        url_port = None
    if not parts.hostname or url_port is None:
        raise InputError(
            f"--rerun connect: URL needs a host and a port, e.g. rerun+http://127.0.0.1:9876/proxy, got {text!r}"
        )
    if url_port == _DROPPED_PORTS[parts.scheme]:
        raise InputError(
            f"--rerun connect: Rerun replaces port {url_port} in a {parts.scheme} URL with its default 9876; "
            f"put the viewer on another port, got {text!r}"
        )
    return text


def parse_rerun_target(
    values: Sequence[str] | None, *, bind: str = LOOPBACK, web_port: int | str = DEFAULT_WEB_PORT
) -> RerunTarget:
    """Validate ``--rerun MODE [ARG]`` (plus ``--rerun-bind``, ``--rerun-web-port``).

    Raises
    ------
    InputError
        One line naming the problem: unknown mode, missing or extra argument, bad URL, port,
        address or file name.
    """
    vals = list(values or ["off"])
    mode, args = vals[0], vals[1:]
    if mode not in MODES:
        raise InputError(f"unknown --rerun mode {mode!r}; {_USAGE}")
    extra_hint = " (put --rerun after the positional arguments)"
    try:
        ipaddress.ip_address(bind)
    except ValueError:
        raise InputError(f"--rerun-bind must be an IP address such as 127.0.0.1, got {bind!r}") from None
    wport = _port(str(web_port), "--rerun-web-port")
    if mode == "off":
        if args:
            raise InputError(f"--rerun off takes no argument, got {args[0]!r}{extra_hint}")
        return RerunTarget("off", bind=bind, web_port=wport)
    if mode in ("spawn", "serve"):
        if len(args) > 1 or (args and not args[0].isdigit()):
            raise InputError(f"--rerun {mode} takes at most a PORT, got {' '.join(args)!r}{extra_hint}")
        port = _port(args[0], f"--rerun {mode} PORT") if args else DEFAULT_GRPC_PORT
        if port < _FIRST_UNPRIVILEGED:
            raise InputError(
                f"--rerun {mode} PORT must be {_FIRST_UNPRIVILEGED}-65535, got {port} (a privileged port; "
                "Rerun would also log port 80 to its default 9876)"
            )
        if mode == "serve" and port == wport:
            raise InputError(f"--rerun serve: gRPC port and --rerun-web-port are both {port}")
        return RerunTarget(mode, port=port, bind=bind, web_port=wport)
    if len(args) != 1:
        what = "a URL" if mode == "connect" else "a FILE.rrd"
        got = f"got {' '.join(args)!r}{extra_hint}" if args else "got none"
        raise InputError(f"--rerun {mode} takes {what}, {got}")
    if mode == "connect":
        return RerunTarget("connect", url=_normalise_url(args[0]), bind=bind, web_port=wport)
    path = Path(args[0])
    if path.suffix != ".rrd":
        raise InputError(f"--rerun save: the file name must end in .rrd, got {args[0]!r}")
    if path.is_dir():
        raise InputError(f"--rerun save: {args[0]!r} is a directory")
    return RerunTarget("save", path=path, bind=bind, web_port=wport)


class _RerunAction(argparse.Action):
    """Validates ``--rerun`` at parse time, so a bad value is one usage line and exit 2."""

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option: str | None = None
    ) -> None:
        try:
            parse_rerun_target(values)
        except InputError as exc:
            raise argparse.ArgumentError(self, str(exc)) from None
        setattr(namespace, self.dest, list(values))


def add_rerun_arguments(parser: argparse.ArgumentParser, *, default: str = "off") -> None:
    """Add ``--rerun MODE [ARG]``, ``--rerun-bind ADDR`` and ``--rerun-web-port PORT``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    default : str
        What the command does without ``--rerun``, as the help text shows it.
    """
    group = parser.add_argument_group("live dashboard (Rerun)")
    group.add_argument(
        "--rerun",
        nargs="+",
        action=_RerunAction,
        metavar=("MODE", "ARG"),
        default=None,
        help=f"off | spawn [PORT] | connect URL | save FILE.rrd | serve [PORT] (default: {default}); "
        "see docs/dashboard.md",
    )
    group.add_argument(
        "--rerun-bind",
        default=LOOPBACK,
        metavar="ADDR",
        help="address the `serve` web viewer binds to (default 127.0.0.1; 0.0.0.0 to share it)",
    )
    group.add_argument(
        "--rerun-web-port",
        default=DEFAULT_WEB_PORT,
        type=int,
        metavar="PORT",
        help=f"HTTP port of the `serve` web viewer (default {DEFAULT_WEB_PORT})",
    )


def recording_id_for(run_id: str) -> str:
    """The Rerun recording id of a run: a UUID derived from ``run_id`` alone (UUID version 5)."""
    if not isinstance(run_id, str) or not run_id:
        raise InputError(f"run id must be a non-empty string, got {run_id!r}")
    return str(uuid.uuid5(_RECORDING_NAMESPACE, run_id))


def _import_rerun() -> Any:
    """Import rerun with its connection-error logging muted and its exit hook time-bounded.

    Rerun's log filter is read at import. Its ``atexit`` hook flushes every sink without a time
    limit, which never returns when a gRPC peer accepts the connection and then stops reading;
    it is replaced by the same hook run for at most :data:`_EXIT_FLUSH_S` seconds (one second
    once a sink was lost: its data is dropped anyway).
    """
    first = "rerun_bindings" not in sys.modules
    previous = os.environ.get("RUST_LOG")
    if first and previous is None:
        os.environ["RUST_LOG"] = _RERUN_LOG_FILTER
    try:
        import rerun
    finally:
        if first and previous is None:
            # Zenoh and others read RUST_LOG later; only Rerun's filter should change.
            os.environ.pop("RUST_LOG", None)
    global _exit_hook_installed
    if not _exit_hook_installed:
        rerun.unregister_shutdown()
        atexit.register(_bounded_rerun_shutdown, rerun.rerun_shutdown)
        _exit_hook_installed = True
    return rerun


_EXIT_FLUSH_S = 5.0
_DEGRADED_WAIT_S = 1.0
_exit_hook_installed = False
_any_sink_lost = threading.Event()


def _bounded_rerun_shutdown(shutdown: Any) -> None:
    worker = threading.Thread(target=shutdown, name="rerun-shutdown", daemon=True)
    worker.start()
    worker.join(_DEGRADED_WAIT_S if _any_sink_lost.is_set() else _EXIT_FLUSH_S)


def _times(t: Any) -> np.ndarray:
    return np.array(t, dtype=float, copy=True).reshape(-1)


def _rows(a: Any, k: int, m: int, name: str) -> np.ndarray:
    arr = np.array(a, dtype=float, copy=True)
    if arr.ndim == 1 and k == 1 and arr.size == m:
        arr = arr.reshape(1, m)
    if arr.shape != (k, m):
        raise ValueError(f"{name} must have shape ({k}, {m}) for {k} time(s), got {arr.shape}")
    return arr


class NullTelemetry:
    """Telemetry for ``--rerun off``: the same methods as :class:`Telemetry`, doing nothing."""

    degraded = False
    degraded_reason: str | None = None
    dropped = 0
    where = "rerun: off"

    def truth(self, t: Any, X: Any, Y: Any) -> None:
        pass

    def band(self, t: Any, lo: Any, hi: Any) -> None:
        pass

    def event(self, ev: Event, periodic_equivalent: int) -> None:
        pass

    def finish(self, t: float, periodic_equivalent: int) -> None:
        pass

    def estimate(self, t: Any, upper: Any, lower: Any, mid: Any) -> None:
        pass

    def received(self, ev: Event, accepted: int, rejected: int) -> None:
        pass

    def status(self, t: float, status: str) -> None:
        pass

    def stream(self, t: float, authenticated: bool) -> None:
        pass

    def close(self, timeout: float = 5.0) -> None:
        pass

    def __enter__(self) -> NullTelemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Columns:
    """Rows accumulated per entity between two sends: one ``send_columns`` each."""

    def __init__(self) -> None:
        self.scalars: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
        self.texts: dict[str, tuple[list[float], list[str], list[str]]] = {}
        self.states: dict[str, tuple[list[float], list[str]]] = {}

    def scalar(self, path: str, t: np.ndarray, v: np.ndarray) -> None:
        ts, vs = self.scalars.setdefault(path, ([], []))
        ts.append(t)
        vs.append(v)

    def text(self, path: str, t: float, text: str, level: str) -> None:
        ts, texts, levels = self.texts.setdefault(path, ([], [], []))
        ts.append(t)
        texts.append(text)
        levels.append(level)

    def state(self, path: str, t: float, state: str) -> None:
        ts, states = self.states.setdefault(path, ([], []))
        ts.append(t)
        states.append(state)

    def __bool__(self) -> bool:
        return bool(self.scalars or self.texts or self.states)


class Telemetry:
    """Non-blocking logging of one process's part of a run to Rerun.

    Parameters
    ----------
    target : RerunTarget
        Anything but ``off`` (use :class:`NullTelemetry`, or :func:`open_telemetry`).
    role : str
        ``"sensor"`` or ``"observer"`` (any name; it appears in messages).
    run_id : str
        Shared by every process of the run: it fixes the recording id.
    design : Design
        Names, units and the event law shown on the dashboard.
    queue_size : int
        Calls buffered before data is dropped. Pass arrays: each call is one slot.
    batch_interval : float
        Seconds between two sends (the live update rate).
    flush_timeout : float
        Seconds a flush may take before the viewer counts as slow or gone.
    """

    def __init__(
        self,
        target: RerunTarget,
        *,
        role: str,
        run_id: str,
        design: Design,
        queue_size: int = 8192,
        batch_interval: float = 0.1,
        flush_timeout: float = 2.0,
    ) -> None:
        if target.mode == "off":
            raise ValueError("Telemetry needs a target other than off; use NullTelemetry")
        if target.mode == "save" and target.path is not None:
            parent = target.path.parent
            try:
                parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(f"--rerun save: cannot create {str(parent)!r}: {exc.strerror}") from None
            if not os.access(parent, os.W_OK):
                raise InputError(f"--rerun save: {str(parent)!r} is not writable")
        self.target = target
        self.role = role
        self.run_id = run_id
        self.recording_id = recording_id_for(run_id)
        self.where = target.describe()
        self._rr = _import_rerun()
        self._design = design
        self._n, self._r = design.system.n, design.system.r
        self._paths: EntityPaths = entity_paths(design.system)
        self._queue: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=queue_size)
        self._batch_interval = batch_interval
        self._flush_timeout = flush_timeout
        self._lock = threading.Lock()
        self._degraded_reason: str | None = None
        self._dropped = 0
        self._closing = threading.Event()
        self._sink_down = threading.Event()
        # Set once the sink was lost: a viewer that came and went may take the next flush with it.
        self._sink_was_lost = threading.Event()
        # Set at the first flush a viewer or server confirmed.
        self._sink_ok = threading.Event()
        self._closed = False
        # Derived on the caller's side so they stay exact even when the queue drops rows.
        self._sent = 0
        self._last_event_t: float | None = None
        self._status: str | None = None
        self._stream: str | None = None
        self._last_band: tuple[np.ndarray, np.ndarray] | None = None
        self._styles: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{role}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ state

    @property
    def degraded(self) -> bool:
        """Whether any telemetry was lost (queue full, viewer unreachable, slow or gone)."""
        return self._degraded_reason is not None

    @property
    def degraded_reason(self) -> str | None:
        return self._degraded_reason

    @property
    def dropped(self) -> int:
        """Calls whose data never reached the sink."""
        return self._dropped

    def _degrade(self, reason: str, dropped: int = 0) -> None:
        with self._lock:
            self._dropped += dropped
            if self._degraded_reason is not None:
                return
            self._degraded_reason = reason
        print(
            f"telemetry degraded: {reason} (the {self.role} keeps running; telemetry data is dropped)",
            file=sys.stderr,
            flush=True,
        )

    def _sink_lost(self, reason: str) -> None:
        """The viewer is unreachable, could not start, or stopped accepting data."""
        self._sink_down.set()
        self._sink_was_lost.set()
        _any_sink_lost.set()
        self._degrade(reason)

    def _put(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._degrade(f"the viewer is not keeping up ({self._queue.maxsize} calls queued)", dropped=1)

    # ------------------------------------------------------------ public API

    def truth(self, t: Any, X: Any, Y: Any) -> None:
        """Sensor: true state ``X`` (k, n) and output ``Y`` (k, r) at plant times ``t`` (k,)."""
        tt = _times(t)
        self._put(("truth", tt, _rows(X, tt.size, self._n, "X"), _rows(Y, tt.size, self._r, "Y")))

    def band(self, t: Any, lo: Any, hi: Any) -> None:
        """Sensor: band edges (k, r) in force from each time ``t`` (k,) on; ``inf`` edges are skipped."""
        tt = _times(t)
        lo_rows, hi_rows = _rows(lo, tt.size, self._r, "lo"), _rows(hi, tt.size, self._r, "hi")
        if tt.size:
            self._last_band = (lo_rows[-1], hi_rows[-1])
        self._put(("band", tt, lo_rows, hi_rows))

    def event(self, ev: Event, periodic_equivalent: int) -> None:
        """Sensor: one transmission, and how many samples a periodic sensor would have sent by ``ev.t``."""
        self._sent += 1
        inter = None if self._last_event_t is None else float(ev.t) - self._last_event_t
        self._last_event_t = float(ev.t)
        y = _rows(ev.y, 1, self._r, "ev.y")[0]
        item = ("event", float(ev.t), y, ev.reason_name, int(ev.output), int(ev.seq), inter, self._sent)
        self._put((*item, int(periodic_equivalent)))

    def finish(self, t: float, periodic_equivalent: int) -> None:
        """Sensor: the run ended at plant time ``t``; held values (band, packet counts) are drawn to ``t``.

        A step plot ends at its last point: without this the band and the counts stop at the last
        event instead of the horizon.
        """
        tt = np.array([float(t)])
        if self._last_band is not None:
            lo, hi = self._last_band
            self._put(("band", tt, lo[None, :], hi[None, :]))
        self._put(("counts", float(t), self._sent, int(periodic_equivalent)))

    def estimate(self, t: Any, upper: Any, lower: Any, mid: Any) -> None:
        """Observer: upper, lower and midpoint estimates (k, n) at plant times ``t`` (k,) or a scalar."""
        tt = _times(t)
        k, n = tt.size, self._n
        self._put(("estimate", tt, _rows(upper, k, n, "upper"), _rows(lower, k, n, "lower"), _rows(mid, k, n, "mid")))

    def received(self, ev: Event, accepted: int, rejected: int) -> None:
        """Observer: a sample it accepted, and its running accepted and rejected counts."""
        y = _rows(ev.y, 1, self._r, "ev.y")[0]
        self._put(("received", float(ev.t), y, int(accepted), int(rejected)))

    def status(self, t: float, status: str) -> None:
        """Observer: the estimate's status (``guaranteed``, ``gap``, ``stale``, ...); logged when it changes."""
        if status == self._status:
            return
        previous, self._status = self._status, status
        self._put(("status", float(t), str(status), previous))

    def stream(self, t: float, authenticated: bool) -> None:
        """Observer: whether the plant's stream is verified under its key (``authenticated`` or
        ``unauthenticated``), a row of its own beside the status; logged when it changes."""
        label = "authenticated" if authenticated else "unauthenticated"
        if label == self._stream:
            return
        self._stream = label
        self._put(("stream", float(t), label))

    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued, flush and close the sink, waiting at most ``timeout`` seconds."""
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        started = time.monotonic()
        deadline = started + timeout
        while self._thread.is_alive() and time.monotonic() < deadline:
            self._thread.join(0.05)
            if self._sink_was_lost.is_set() or (self.target.mode != "save" and not self._sink_ok.is_set()):
                # The data is lost anyway, or the peer never confirmed a flush (it may never answer:
                # a socket that accepts and stays silent, a port Rerun's URL parser replaced): do not
                # keep the caller waiting long for it. A file sink is always waited for.
                deadline = min(deadline, time.monotonic() + _DEGRADED_WAIT_S)
        if self._thread.is_alive():
            _any_sink_lost.set()  # the exit hook then waits briefly too
            waited = time.monotonic() - started
            self._degrade(f"could not finish sending within {waited:.2g} s; the recording may miss its end")

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -------------------------------------------------------- worker thread

    def _run(self) -> None:
        rec = None
        try:
            rec = self._open()
        except Exception as exc:  # a broken sink must never take the service down
            self._sink_lost(f"cannot start Rerun ({_first_line(exc)})")
        styled: set[str] = set()
        live = rec is not None
        last_flush = time.monotonic()
        while True:
            closing = self._closing.is_set()
            if not closing and self._queue.qsize() < self._queue.maxsize // 2:
                self._closing.wait(self._batch_interval)
            items = self._drain()
            if items:
                if not live:
                    self._degrade("no Rerun sink", dropped=len(items))
                else:
                    try:
                        self._send(rec, self._encode(items), styled)
                    except Exception as exc:
                        self._degrade(f"logging failed ({_first_line(exc)})", dropped=len(items))
            if rec is not None and (closing or time.monotonic() - last_flush > 1.0):
                # A slow or vanished viewer shows up here; keep dropping until a flush succeeds,
                # so at most one interval of data waits inside the SDK.
                live = self._flush(rec)
                last_flush = time.monotonic()
            if closing and self._queue.empty():
                break
        if rec is not None:
            try:
                rec.disconnect()  # closes a file sink (writes its footer) or the gRPC stream
            except Exception as exc:
                self._degrade(f"closing the Rerun sink failed ({_first_line(exc)})")

    def _drain(self) -> list[tuple[Any, ...]]:
        items: list[tuple[Any, ...]] = []
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                return items

    def _flush(self, rec: Any) -> bool:
        try:
            rec.flush(timeout_sec=self._flush_timeout)
            self._sink_down.clear()
            self._sink_ok.set()
            return True
        except Exception as exc:
            self._sink_lost(f"the viewer is slow or gone ({_first_line(exc)})")
            return False

    def _open(self) -> Any:
        """Create the recording stream and its sink; ``None`` (and degraded) if there is none."""
        rr = self._rr
        t = self.target
        blueprint = build_blueprint(self._paths, self._design)
        self._styles = series_styles(self._paths, self._design)
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        if t.mode == "save":
            rec.save(t.path, default_blueprint=blueprint)
        elif t.mode == "connect":
            assert t.url is not None
            parts = urlsplit(t.url)
            host, port = parts.hostname or LOOPBACK, parts.port or DEFAULT_GRPC_PORT
            if not port_open(host, port, timeout=1.0):
                self._sink_lost(f"no Rerun viewer or server answers at {t.url}")
                return None
            rec.connect_grpc(t.url, default_blueprint=blueprint)
        elif t.mode == "spawn":
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                self._sink_lost("--rerun spawn needs a display (DISPLAY is unset); use --rerun serve or save FILE.rrd")
                return None
            if not self._ensure_viewer(LOOPBACK, t.port, lambda: start_native_viewer(t.port), "viewer"):
                return None
            rec.connect_grpc(grpc_url(LOOPBACK, t.port), default_blueprint=blueprint)
        elif t.mode == "serve":
            host = LOOPBACK if t.bind in ("0.0.0.0", "::") else t.bind
            if not self._ensure_viewer(
                host, t.port, lambda: start_web_viewer(t.port, t.web_port, bind=t.bind), "web viewer"
            ):
                return None
            rec.connect_grpc(grpc_url(host, t.port), default_blueprint=blueprint)
        rec.send_recording_name(f"etpo {self.run_id}")
        rec.send_property("etpo", rr.AnyValues(run_id=self.run_id, design_id=self._design.design_id))
        return rec

    def _ensure_viewer(self, host: str, port: int, start: Callable[[], RerunProcess], what: str) -> bool:
        """Whether a viewer listens on ``host:port``, after starting one with ``start`` if none did.

        The other process of a run may be starting one at the same moment: if ours fails to
        start but the port answers, the other one won the race and this process joins it.
        """
        if port_open(host, port):
            return self._join(host, port, what)
        try:
            proc = start()
        except InputError as exc:
            if port_open(host, port):
                return self._join(host, port, what)
            self._sink_lost(f"the {what} did not start: {exc}")
            return False
        where = f"at {proc.web_url}" if proc.web_url else f"on {host}:{port}"
        print(
            f"rerun: {what} {where} (pid {proc.pid}; it keeps running after this process, stop it with "
            f"`kill {proc.pid}`)",
            file=sys.stderr,
            flush=True,
        )
        return True

    def _join(self, host: str, port: int, what: str) -> bool:
        """Join what listens on ``host:port`` if it is a Rerun viewer; else degrade (never log to a stranger)."""
        if not is_rerun_server(host, port):
            self._sink_lost(f"{host}:{port} is taken by something that is not a Rerun {what}; choose another port")
            return False
        print(f"rerun: joining the {what} already listening on {host}:{port}", file=sys.stderr, flush=True)
        return True

    def _encode(self, items: list[tuple[Any, ...]]) -> _Columns:
        p = self._paths
        names = self._design.system.output_names
        cols = _Columns()
        for item in items:
            kind = item[0]
            if kind == "truth":
                _, t, X, Y = item
                for i, path in enumerate(p.truth_x):
                    cols.scalar(path, t, X[:, i])
                for j, path in enumerate(p.truth_y):
                    cols.scalar(path, t, Y[:, j])
            elif kind == "band":
                _, t, lo, hi = item
                for j in range(self._r):
                    cols.scalar(p.band_lo[j], t, lo[:, j])
                    cols.scalar(p.band_hi[j], t, hi[:, j])
            elif kind == "event":
                _, t, y, reason, output, seq, inter, sent, periodic = item
                tt = np.array([t])
                for j, path in enumerate(p.event_y):
                    cols.scalar(path, tt, y[j : j + 1])
                if inter is not None:
                    cols.scalar(p.inter_event, tt, np.array([inter]))
                cols.scalar(p.sent, tt, np.array([float(sent)]))
                cols.scalar(p.periodic, tt, np.array([float(periodic)]))
                on = f" on {names[output]}" if 0 <= output < len(names) else ""
                values = ", ".join(f"{v:.6g}" for v in y)
                cols.text(p.event_log, t, f"sample #{seq} at t={t:.6g} s: {reason}{on}, y=[{values}]", "INFO")
            elif kind == "counts":
                _, t, sent, periodic = item
                tt = np.array([t])
                cols.scalar(p.sent, tt, np.array([float(sent)]))
                cols.scalar(p.periodic, tt, np.array([float(periodic)]))
            elif kind == "estimate":
                _, t, upper, lower, mid = item
                for i in range(self._n):
                    cols.scalar(p.upper[i], t, upper[:, i])
                    cols.scalar(p.lower[i], t, lower[:, i])
                    cols.scalar(p.mid[i], t, mid[:, i])
            elif kind == "received":
                _, t, y, accepted, rejected = item
                tt = np.array([t])
                for j, path in enumerate(p.received_y):
                    cols.scalar(path, tt, y[j : j + 1])
                cols.scalar(p.accepted, tt, np.array([float(accepted)]))
                cols.scalar(p.rejected, tt, np.array([float(rejected)]))
            elif kind == "status":
                _, t, status, previous = item
                cols.state(p.status, t, status)
                level = "WARN" if status in WARNING_STATUSES else "INFO"
                cols.text(p.observer_log, t, f"status {previous or 'start'} -> {status} at t={t:.6g} s", level)
            elif kind == "stream":
                _, t, label = item
                cols.state(p.stream, t, label)
                cols.text(
                    p.observer_log, t, f"stream {label} at t={t:.6g} s", "INFO" if label == "authenticated" else "WARN"
                )
        return cols

    def _send(self, rec: Any, cols: _Columns, styled: set[str]) -> None:
        rr = self._rr

        def send(path: str, times: Any, columns: Any) -> None:
            if path not in styled:
                # Static style (legend name, colour, step interpolation) the first time a path has data.
                style = self._styles.get(path)
                if style is not None:
                    rec.log(path, style, static=True, strict=True)
                styled.add(path)
            rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=times)], columns=columns, strict=True)

        for path, (ts, vs) in cols.scalars.items():
            t, v = np.concatenate(ts), np.concatenate(vs)
            keep = np.isfinite(v) & np.isfinite(t)
            if not keep.all():
                t, v = t[keep], v[keep]
            if t.size:
                send(path, t, rr.Scalars.columns(scalars=v))
        for path, (tl, texts, levels) in cols.texts.items():
            send(path, tl, rr.TextLog.columns(text=texts, level=levels))
        for path, (tl, states) in cols.states.items():
            send(path, tl, rr.StateChange.columns(state=states))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def open_telemetry(
    target: RerunTarget, *, role: str, run_id: str, design: Design, **options: Any
) -> Telemetry | NullTelemetry:
    """:class:`NullTelemetry` for ``off``, else a started :class:`Telemetry` (``options`` go to it)."""
    if target.mode == "off":
        return NullTelemetry()
    return Telemetry(target, role=role, run_id=run_id, design=design, **options)


def telemetry_from_args(
    args: argparse.Namespace, *, role: str, run_id: str, design: Design
) -> Telemetry | NullTelemetry:
    """Telemetry for a service from the flags :func:`add_rerun_arguments` added.

    Raises
    ------
    InputError
        For a bad ``--rerun`` value (also when ``args`` was built without the parser).
    """
    target = parse_rerun_target(
        getattr(args, "rerun", None),
        bind=getattr(args, "rerun_bind", LOOPBACK),
        web_port=getattr(args, "rerun_web_port", DEFAULT_WEB_PORT),
    )
    return open_telemetry(target, role=role, run_id=run_id, design=design)
