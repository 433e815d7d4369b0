"""Zenoh configuration from command-line flags, and opening a session with one-line errors.

The flags follow the zenoh-python examples::

    -m/--mode peer|client      (not for the router, which is always in router mode)
    -e/--connect ENDPOINT      (repeatable) e.g. tcp/127.0.0.1:7447
    -l/--listen ENDPOINT       (repeatable)
    --cfg FILE.json5           a full Zenoh configuration; the flags above override it
    --no-multicast-scouting    do not look for peers and routers by UDP multicast
    --lease SEC                Zenoh lease of this process's links (default 10 s)

Choices made here (each overridable with the flags or ``--cfg``):

- Endpoints given with ``-e`` must be reachable when the session opens, in every mode: a
  sensor that silently waits for a router that was mistyped would look like a sensor with
  nothing to say. (Zenoh's default does this only for clients.) Once open, Zenoh reconnects by
  itself if the link drops.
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
import math
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from etpo.shared.errors import InputError
from etpo.shared.shutdown import ShutdownGuard, StopFlag

__all__ = [
    "DEFAULT_PEER_LISTEN",
    "DEFAULT_ROUTER_LISTEN",
    "MODES",
    "add_zenoh_arguments",
    "config_from_args",
    "open_session",
    "service_session",
    "zenoh_error_text",
]

MODES = ("peer", "client")
DEFAULT_PEER_LISTEN = "tcp/127.0.0.1:0"
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"

#: Bounds of ``--lease`` [s]: below 0.1 s a loaded machine misses keep-alives and drops healthy links.
_LEASE_MIN, _LEASE_MAX = 0.1, 3600.0
#: Keep-alive messages per lease (Zenoh's default): one lost keep-alive does not end the link.
_KEEP_ALIVES_PER_LEASE = 4

# Zenoh appends the Rust source location (" at /root/.cargo/.../x.rs:447.") to its messages.
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error message on one line, without the Rust source location."""
    text = _RUST_LOCATION.sub("", str(exc))
    return " ".join(text.split()) or type(exc).__name__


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
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; must be reachable at start)",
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
        If the configuration file or an endpoint is malformed.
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
    return conf


def open_session(conf: zenoh.Config, what: str = "zenoh session") -> zenoh.Session:
    """Open a Zenoh session; failure (unreachable endpoint, port in use) becomes :class:`InputError`.

    With ``RUST_LOG`` set (e.g. ``RUST_LOG=zenoh=info``), Zenoh's own log goes to stderr: the
    way to see why a link closed or a lease expired.
    """
    if os.environ.get("RUST_LOG"):
        zenoh.try_init_log_from_env()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise InputError(f"cannot open the {what}: {zenoh_error_text(exc)}") from None


@contextmanager
def service_session(
    conf: zenoh.Config, what: str, guard: ShutdownGuard | None = None
) -> Iterator[tuple[zenoh.Session, StopFlag]]:
    """Open a session, then catch SIGINT/SIGTERM in a :class:`StopFlag`; always close the session.

    The handlers are installed only once the session is open: ``zenoh.open`` runs in native
    code, where a Python handler would not run until it returns, so a signal during a slow
    open must keep its default effect (end the process).

    Everything from the open to the end of the close runs under ``guard``
    (:class:`~etpo.shared.shutdown.ShutdownGuard`): after the first signal the process has its grace
    to stop cleanly, even if a Zenoh call never returns. A caller that passes its own guard has
    entered it (to cover more than the session); without one, a guard named ``what`` is used.
    """
    g = ShutdownGuard(what) if guard is None else guard
    with g if guard is None else contextlib.nullcontext():
        session = open_session(conf, what)
        try:
            with StopFlag() as stop:
                yield session, stop
        finally:
            g.phase = "closing the Zenoh session"
            session.close()
