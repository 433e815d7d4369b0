"""Zenoh configuration from command-line flags, and opening a session with one-line errors.

The flags follow the zenoh-python examples::

    -m/--mode peer|client      (not for the router, which is always in router mode)
    -e/--connect ENDPOINT      (repeatable) e.g. tcp/127.0.0.1:7447
    -l/--listen ENDPOINT       (repeatable)
    --cfg FILE.json5           a full Zenoh configuration; the flags above override it
    --no-multicast-scouting    do not look for peers and routers by UDP multicast
    --lease SEC                Zenoh lease of this process's links (default 10 s)
    --connect-retry SEC        keep trying to reach the -e endpoints for SEC seconds (default 30)

Choices made here (each overridable with the flags or ``--cfg``):

- Endpoints given with ``-e`` must be reachable when the session opens, in every mode: a
  sensor that silently waits for a router that was mistyped would look like a sensor with
  nothing to say. (Zenoh's default does this only for clients.) Once open, Zenoh reconnects by
  itself if the link drops.
- Boot order does not matter: for ``--connect-retry`` seconds of wall-clock time (default 30;
  0 = one attempt of at most 3 s) a failed open is tried again once a second, each attempt
  bounded by the time left, with one log line a second naming the endpoint and the cause in
  plain words (:mod:`etpo.shared.connect_errors`); then it is one :class:`InputError`. Causes
  that waiting cannot fix (a TLS certificate, a password, tcp/ to a tls/ listener, a protocol
  the configuration rules out) end the wait at once. Zenoh's error names no cause, so it is learned from a
  child process that repeats the open with Zenoh's log on (:mod:`etpo.shared.zenoh_probe`); the
  raw texts are logged at ``--log-level debug``.
- ``--lease`` matters on the side whose death must be noticed: a *frozen* process (stopped,
  hung, its host cut off) keeps its sockets open, so its peers notice only when nothing has
  arrived for the lease (``transport/link/tx/lease``; the keep-alive is sent 4 times per lease).
  A *killed* process's sockets close at once and its liveliness tokens go within milliseconds,
  whatever the lease. A sensor run with ``--lease 1`` is marked stale about 1 s after it froze.
- A peer or router started without ``-l`` listens on loopback only (``tcp/127.0.0.1:0`` for
  a peer, ``tcp/127.0.0.1:7447`` for the router), never on every interface by surprise. Pass
  ``-l tcp/0.0.0.0:7447`` to accept other hosts.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from etpo.shared.connect_errors import clean_zenoh_text, describe, explain
from etpo.shared.errors import InputError
from etpo.shared.shutdown import ShutdownGuard, StopFlag
from etpo.shared.zenoh_probe import OPEN_TIMEOUT_KEY, Probe, start_probe

__all__ = [
    "DEFAULT_CONNECT_RETRY",
    "DEFAULT_PEER_LISTEN",
    "DEFAULT_ROUTER_LISTEN",
    "MODES",
    "add_zenoh_arguments",
    "config_from_args",
    "connect_retry_from_args",
    "open_session",
    "service_session",
    "zenoh_error_text",
]

MODES = ("peer", "client")
DEFAULT_PEER_LISTEN = "tcp/127.0.0.1:0"
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"

#: ``--connect-retry`` [s]: long enough for a router booting beside the service on an edge device.
DEFAULT_CONNECT_RETRY = 30.0
#: Upper bound of ``--connect-retry`` [s] (a day); a supervisor restarting the service covers longer.
_RETRY_MAX = 86400.0
#: Seconds between two attempts to open (and between two "waiting for" lines).
_RETRY_PERIOD = 1.0
#: ``--connect-retry 0``: the one attempt's bound [s], probe included (Zenoh's own is 10 s per endpoint).
_ONE_ATTEMPT = 3.0
#: Least time [s] an attempt is given; a wait with less left starts no new attempt.
_MIN_ATTEMPT = 0.5
#: An open still running after this long [s] gets its probe started beside it.
_PROBE_AFTER = 0.5
#: How long past the end of the wait the probe's answer is awaited [s] (the child's start-up).
_PROBE_GRACE = 1.0
#: Zenoh's default ``transport/unicast/open_timeout`` [s].
_ZENOH_OPEN_TIMEOUT = 10.0

log = logging.getLogger("etpo.zenoh")

#: Bounds of ``--lease`` [s]: below 0.1 s a loaded machine misses keep-alives and drops healthy links.
_LEASE_MIN, _LEASE_MAX = 0.1, 3600.0
#: Keep-alive messages per lease (Zenoh's default): one lost keep-alive does not end the link.
_KEEP_ALIVES_PER_LEASE = 4


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error message on one line, without the Rust source location."""
    return clean_zenoh_text(str(exc)) or type(exc).__name__


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, router: bool = False) -> None:
    """Add the Zenoh flags to ``parser`` (``router=True`` omits ``--mode``)."""
    g = parser.add_argument_group("zenoh")
    if not router:
        g.add_argument(
            "-m",
            "--mode",
            choices=MODES,
            default=None,
            help="session mode (default: peer, or the --cfg file's); use client behind a router",
        )
    g.add_argument(
        "-e",
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; waited for, see --connect-retry)",
    )
    default_listen = DEFAULT_ROUTER_LISTEN if router else DEFAULT_PEER_LISTEN
    g.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {default_listen}, loopback only)",
    )
    g.add_argument("--cfg", metavar="FILE.json5", default=None, help="Zenoh configuration file (JSON5)")
    g.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="disable discovery of peers and routers by UDP multicast",
    )
    g.add_argument(
        "--lease",
        type=float,
        default=None,
        metavar="SEC",
        help="Zenoh link lease: peers declare this process gone after SEC silent seconds (default 10)",
    )
    g.add_argument(
        "--connect-retry",
        type=float,
        default=DEFAULT_CONNECT_RETRY,
        metavar="SEC",
        help=f"keep trying to reach the -e endpoints for SEC seconds, once a second, saying why on stderr "
        f"(default {DEFAULT_CONNECT_RETRY:g}; 0 = try once)",
    )


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise InputError(f"invalid Zenoh setting {key} = {value!r}: {zenoh_error_text(exc)}") from None


def _check_endpoint(endpoint: str, flag: str) -> str:
    # Zenoh accepts nearly any string here and only fails at open(); catch the obvious mistakes early.
    if not isinstance(endpoint, str) or not re.fullmatch(r"[a-z][a-z0-9+-]*/\S+", endpoint):
        raise InputError(f"{flag} {endpoint!r} is not an endpoint; expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return endpoint


def _load_cfg(path: str) -> zenoh.Config:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"Zenoh configuration file {path!r} does not exist")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise InputError(f"Zenoh configuration file {path!r} is invalid: {zenoh_error_text(exc)}") from None


def config_from_args(args: argparse.Namespace, *, mode: str | None = None) -> zenoh.Config:
    """Build a :class:`zenoh.Config` from the parsed Zenoh flags.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by a parser that :func:`add_zenoh_arguments` extended.
    mode : str, optional
        Forces the mode (``"router"`` for ``etpo router``); otherwise ``args.mode``.

    Raises
    ------
    InputError
        If the configuration file or an endpoint is malformed, or an endpoint's protocol is one
        the configuration's ``transport/link/protocols`` rules out (``tcp/`` in a tls-only file).
    """
    conf = _load_cfg(args.cfg) if args.cfg else zenoh.Config()
    chosen = mode or getattr(args, "mode", None)
    if chosen is None and not args.cfg:
        chosen = "peer"
    if chosen is not None:
        _insert(conf, "mode", chosen)
    connect = [_check_endpoint(e, "--connect") for e in args.connect]
    listen = [_check_endpoint(e, "--listen") for e in args.listen]
    if connect:
        _insert(conf, "connect/endpoints", connect)
        every_mode = {"router": True, "peer": True, "client": True}
        _insert(conf, "connect/exit_on_failure", every_mode)
        # One attempt: Zenoh's peer default retries forever, and open() cannot be interrupted.
        _insert(conf, "connect/timeout_ms", {"router": 0, "peer": 0, "client": 0})
    if listen:
        _insert(conf, "listen/endpoints", listen)
    elif not args.cfg:
        default = DEFAULT_ROUTER_LISTEN if chosen == "router" else DEFAULT_PEER_LISTEN
        # Clients do not listen at all; the key is per mode, so setting it for them is harmless.
        _insert(conf, "listen/endpoints", {"router": [default], "peer": [default]})
    if args.no_multicast_scouting:
        _insert(conf, "scouting/multicast/enabled", False)
    lease = getattr(args, "lease", None)
    if lease is not None:
        if not math.isfinite(lease) or not _LEASE_MIN <= lease <= _LEASE_MAX:
            raise InputError(f"--lease must be between {_LEASE_MIN:g} and {_LEASE_MAX:g} seconds, got {lease}")
        _insert(conf, "transport/link/tx/lease", round(lease * 1000))
        _insert(conf, "transport/link/tx/keep_alive", _KEEP_ALIVES_PER_LEASE)
    in_file = f"in {args.cfg}"
    _check_protocols(
        conf,
        {
            "connect/endpoints": "-e" if connect else f"connect/endpoints {in_file}",
            "listen/endpoints": "-l" if listen else f"listen/endpoints {in_file}",
        },
    )
    return conf


def connect_retry_from_args(args: argparse.Namespace) -> float:
    """The validated ``--connect-retry`` [s] (``0`` when the parser has no such flag)."""
    retry = getattr(args, "connect_retry", 0.0)
    if not math.isfinite(retry) or not 0.0 <= retry <= _RETRY_MAX:
        raise InputError(f"--connect-retry must be between 0 and {_RETRY_MAX:g} seconds, got {retry}")
    return float(retry)


def _far_end(conf: zenoh.Config) -> str:
    """What the connect endpoints are, for the messages: "router" (client and router mode), else "router or peer"."""
    try:
        mode = json.loads(conf.get_json("mode"))
    except (zenoh.ZError, ValueError):
        mode = None
    return "router or peer" if mode == "peer" else "router"


def _endpoints(conf: zenoh.Config, key: str) -> list[str]:
    """The endpoints under ``key`` for the configured mode (the value may be a list or a per-mode table)."""
    try:
        value = json.loads(conf.get_json(key))
        mode = json.loads(conf.get_json("mode")) or "peer"
    except (zenoh.ZError, ValueError):
        return []
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [e for e in value if isinstance(e, str)] if isinstance(value, list) else []


def _check_protocols(conf: zenoh.Config, sources: dict[str, str]) -> None:
    """Endpoints that the configuration's ``transport/link/protocols`` rules out: one line, before any open.

    ``sources`` names where each key's endpoints came from (``-e``, or ``connect/endpoints in FILE``).
    """
    try:
        allowed = json.loads(conf.get_json("transport/link/protocols"))
    except (zenoh.ZError, ValueError):
        return
    if not isinstance(allowed, list):
        return
    allowed = [str(a).lower() for a in allowed]
    for key, source in sources.items():
        for endpoint in _endpoints(conf, key):
            protocol = endpoint.split("/", 1)[0].lower()
            if protocol not in allowed:
                only = ", ".join(f"{a}/" for a in allowed) or "no"
                use = f": use {allowed[0]}/HOST:PORT" if allowed else ""
                raise InputError(
                    f"the configuration allows only {only} endpoints (transport/link/protocols), "
                    f"but {source} gives {endpoint}{use}"
                )


def _open_timeout(conf: zenoh.Config) -> float:
    """The configuration's bound [s] on opening one link (Zenoh's ``transport/unicast/open_timeout``)."""
    try:
        return float(json.loads(conf.get_json(OPEN_TIMEOUT_KEY))) / 1000.0
    except (zenoh.ZError, ValueError, TypeError):
        return _ZENOH_OPEN_TIMEOUT


class _Wait:
    """One :func:`open_session`: what is known of the wait, shared by the opening thread and a ticker
    thread that says it once a second and starts the probe beside an open that takes over a second."""

    def __init__(self, conf: zenoh.Config, retry: float, start: float, deadline: float) -> None:
        self.conf, self.retry, self.start, self.deadline = conf, retry, start, deadline
        endpoints = _endpoints(conf, "connect/endpoints")
        self.waits_for_endpoints = bool(endpoints)
        self.count = max(1, len(endpoints))
        self.limit = _open_timeout(conf)
        self.reason = f"the {_far_end(conf)} at {', '.join(endpoints) or 'the connect endpoints'}: no answer yet"
        self._lock = threading.Lock()
        self._next_line = start
        self._open_since: float | None = None
        self._probe: Probe | None = None
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="etpo-connect-wait", daemon=True)

    def __enter__(self) -> _Wait:
        self._ticker.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._ticker.join()
        probe = self.end_attempt()
        if probe is not None:
            probe.cancel()

    def timeout(self, now: float) -> float:
        """Seconds per endpoint for an open starting ``now``: the time left shared by the endpoints,
        at most the configuration's own bound and at least :data:`_MIN_ATTEMPT` in all."""
        return min(self.limit, max(self.deadline - now, _MIN_ATTEMPT) / self.count)

    def begin_attempt(self, now: float) -> None:
        with self._lock:
            self._open_since, self._probe = now, None

    def end_attempt(self) -> Probe | None:
        """The attempt is over; the probe started beside it, if any."""
        with self._lock:
            probe, self._open_since, self._probe = self._probe, None, None
        return probe

    def say(self, now: float) -> None:
        """The waiting line, if one is due (at most one a second, none at or after ``retry`` s)."""
        with self._lock:
            elapsed = now - self.start
            if self.retry <= 0 or now < self._next_line or elapsed >= self.retry:
                return
            log.warning("waiting for %s (%d s of %g s)", self.reason, int(elapsed), self.retry)
            self._next_line = self.start + (math.floor(elapsed / _RETRY_PERIOD) + 1) * _RETRY_PERIOD

    def _tick(self) -> None:
        if not self.waits_for_endpoints:
            return  # nothing to wait for: an open without connect endpoints fails or succeeds by itself
        while True:
            now = time.monotonic()
            due = self.start + (math.floor((now - self.start) / _RETRY_PERIOD) + 1) * _RETRY_PERIOD
            if self._stop.wait(max(0.0, due - now)):
                return
            now = time.monotonic()
            with self._lock:
                if self._open_since is not None and self._probe is None and now - self._open_since >= _PROBE_AFTER:
                    self._probe = start_probe(self.conf, self.timeout(now))
            self.say(now)


def open_session(conf: zenoh.Config, what: str = "zenoh session", *, retry: float = 0.0) -> zenoh.Session:
    """Open a Zenoh session; for ``retry`` seconds of wall-clock time, try again once a second while
    the endpoints are not reachable (see the module docstring).

    The wait ends ``retry`` seconds after the start (``retry=0``: one attempt of at most
    :data:`_ONE_ATTEMPT` s): each attempt's open is given the time left (``transport/unicast/open_timeout``,
    shared by the connect endpoints, which Zenoh tries one after the other; at most the
    configuration's own value, 10 s by default), and so is the probe that learns why it failed.
    The session keeps the open timeout of the attempt that opened it (for its reconnections). An
    open still running after a second gets its probe started beside it.

    Once a second while it waits, one warning on ``etpo.zenoh`` says so with the true elapsed time,
    e.g. ``waiting for the router at tcp/127.0.0.1:7447: connection refused (3 s of 30 s)``
    (``no answer yet`` while an open is still running and the cause is not known); at debug level,
    Zenoh's raw texts too. With ``RUST_LOG`` set (e.g. ``RUST_LOG=zenoh=info``), Zenoh's own log
    goes to stdout: the way to see why a link closed or a lease expired.

    Raises
    ------
    InputError
        One line in plain words: the cause per endpoint, and how long it waited, when the wait is
        over or the cause is one waiting cannot fix; or Zenoh's text for other failures
        (listening on an address in use, say).
    """
    if os.environ.get("RUST_LOG"):
        zenoh.try_init_log_from_env()
    start = time.monotonic()
    deadline = start + (retry if retry > 0 else _ONE_ATTEMPT)
    rechecked = False
    with _Wait(conf, retry, start, deadline) as wait:
        while True:
            now = time.monotonic()
            _insert(conf, OPEN_TIMEOUT_KEY, max(1, round(wait.timeout(now) * 1000)))
            wait.begin_attempt(now)
            try:
                session: zenoh.Session | None = zenoh.open(conf)
            except zenoh.ZError as exc:
                session, raw = None, zenoh_error_text(exc)
            probe = wait.end_attempt()
            if session is not None:
                if probe is not None:
                    probe.cancel()
                return session
            log.debug("%s: zenoh.open failed: %s", what, raw)
            if probe is None:
                probe = start_probe(conf, wait.timeout(time.monotonic()))
            result = probe.result(until=max(deadline, time.monotonic()) + _PROBE_GRACE)
            log.debug("%s: Zenoh's log of the same open in a child process: %s", what, result.log.strip() or "(none)")
            if result.opened:
                # The endpoints are reachable: either they came up a moment ago (try once more at once)
                # or the failure is elsewhere, e.g. a listen address in use, which waiting does not fix.
                if rechecked:
                    raise InputError(f"cannot open the {what}: {raw}")
                rechecked = True
                continue
            failures = explain(result.log)
            reason = f"the {_far_end(conf)} {describe(failures)}" if failures else raw
            if (failures and not any(f.transient for f in failures)) or retry <= 0:
                raise InputError(f"cannot open the {what}: {reason}")
            wait.reason = reason
            now = time.monotonic()
            wait.say(now)
            next_at = start + (math.floor((now - start) / _RETRY_PERIOD) + 1) * _RETRY_PERIOD
            if next_at > deadline - _MIN_ATTEMPT:
                time.sleep(max(0.0, deadline - now))
                raise InputError(f"cannot open the {what}: {reason} (gave up after {int(time.monotonic() - start)} s)")
            time.sleep(next_at - now)


@contextmanager
def service_session(
    conf: zenoh.Config, what: str, guard: ShutdownGuard | None = None, *, retry: float = 0.0
) -> Iterator[tuple[zenoh.Session, StopFlag]]:
    """Open a session (:func:`open_session` with ``retry``), then catch SIGINT/SIGTERM in a
    :class:`StopFlag`; always close the session.

    The handlers are installed only once the session is open: ``zenoh.open`` runs in native
    code, where a Python handler would not run until it returns, so a signal during a slow
    open, or while waiting for the router, must keep its default effect (end the process).

    Everything from the open to the end of the close runs under ``guard``
    (:class:`~etpo.shared.shutdown.ShutdownGuard`): after the first signal the process has its grace
    to stop cleanly, even if a Zenoh call never returns. A caller that passes its own guard has
    entered it (to cover more than the session); without one, a guard named ``what`` is used.
    """
    g = ShutdownGuard(what) if guard is None else guard
    with g if guard is None else contextlib.nullcontext():
        session = open_session(conf, what, retry=retry)
        try:
            with StopFlag() as stop:
                yield session, stop
        finally:
            g.phase = "closing the Zenoh session"
            session.close()
