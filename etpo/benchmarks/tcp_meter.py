"""Bytes a client exchanges, metered without root: a counting TCP relay on loopback.

``etpo bench packets`` measures bytes on the wire with veth interface counters in network
namespaces (:class:`~etpo.benchmarks.netlab.NetLab`), which need root and iproute2. Without them,
:class:`LoopbackLab` runs every host on 127.0.0.1 and puts a :class:`CountingRelay` between the
sensor and the router::

    sensor --> relay (127.0.0.1:R, counts) --> router (127.0.0.1:S)     observers --> router (127.0.0.1:O)

The relay counts what crosses it at the TCP payload level: for the sensor's connection, the bytes
it sent (``tx``) and received (``rx``), i.e. Zenoh's framing, handshake, declarations, keep-alives
and close, but no IP/TCP/Ethernet headers, no acknowledgements and no retransmissions. Instead of
packets it counts ``recv()`` chunks (one per read that returned data), which follow the segments
only loosely: the kernel may merge segments that arrive between two reads. A netns measurement
of the same run is, roughly, these bytes plus one header per segment in each direction
(``docs/benchmarks.md`` gives the measured conversion).

Both labs share the small interface ``etpo bench packets`` uses (:class:`etpo.benchmarks.packets.WireLab`):
``router_listen``, ``endpoint(host)``, ``exec_prefix(host)``, ``counters("sensor")``, ``wire_mode``,
``wire_method``, ``count_unit`` and ``close()``.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time

from etpo.benchmarks.netlab import HOSTS, Counters
from etpo.processes import free_port

__all__ = ["CountingRelay", "LoopbackLab"]

LOOPBACK = "127.0.0.1"
#: Seconds between checks of the stop flag by blocked threads (bounds how long close() waits).
_POLL = 0.1
#: Largest read; Zenoh's batches are at most 64 KiB, so one batch seldom needs two reads.
_CHUNK = 65536
#: Seconds counters() waits for data already in the relay's sockets to be read and counted.
_SETTLE = 0.5
_JOIN = 2.0


class _Pump:
    """One direction of one relayed connection: read ``src``, count, write ``dst``."""

    def __init__(self, src: socket.socket, dst: socket.socket, direction: str) -> None:
        self.src = src
        self.dst = dst
        self.direction = direction
        self.done = False
        self.thread: threading.Thread | None = None


class _Connection:
    """The two sockets and two pumps of one relayed client connection."""

    def __init__(self, client: socket.socket, upstream: socket.socket) -> None:
        self.client = client
        self.upstream = upstream
        self.pumps = (_Pump(client, upstream, "tx"), _Pump(upstream, client, "rx"))
        self.closed = False

    def shutdown(self) -> None:
        """Wake both pumps (their ``select`` sees EOF) without closing the descriptors under them."""
        for s in (self.client, self.upstream):
            with contextlib.suppress(OSError):  # already shut or reset: nothing left to wake
                s.shutdown(socket.SHUT_RDWR)

    def close_sockets(self) -> None:
        for s in (self.client, self.upstream):
            s.close()


class CountingRelay:
    """A TCP relay on loopback that forwards each accepted connection to ``target`` and counts the traffic.

    Every accepted connection gets its own connection to ``target`` and two threads, one per
    direction. Counts are summed over all connections since the relay started: ``tx`` is what the
    clients sent towards ``target``, ``rx`` what came back. A read and its count happen under one
    lock, so :meth:`counters` can wait until nothing is left unread in the relay's sockets and
    return totals that include everything the clients had sent by then.

    Parameters
    ----------
    target : tuple of (str, int)
        Where connections go (the router's sensor-side listener).
    host : str
        Address the relay listens on; it binds port 0, so the kernel picks a free port (no race).
    max_connections : int
        Connections relayed at once; more are accepted and closed at once (counted in
        :attr:`refused`), so a misbehaving client cannot make the relay start unbounded threads.

    Attributes
    ----------
    address : tuple of (str, int)
        Where the relay listens.
    accepted, refused, failed : int
        Connections relayed, turned away (``max_connections`` reached), and dropped because
        ``target`` did not accept.
    """

    def __init__(self, target: tuple[str, int], *, host: str = LOOPBACK, max_connections: int = 16) -> None:
        self.target = target
        self.max_connections = max_connections
        self.accepted = 0
        self.refused = 0
        self.failed = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        # [bytes, chunks] per direction.
        self._counts = {"tx": [0, 0], "rx": [0, 0]}
        self._connections: list[_Connection] = []
        self._listener = socket.create_server((host, 0))
        self._listener.settimeout(_POLL)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._acceptor = threading.Thread(target=self._accept_loop, name="tcp-meter-accept", daemon=True)
        self._acceptor.start()

    # --- threads -----------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                live = sum(1 for c in self._connections if not c.closed)
            if live >= self.max_connections or self._stop.is_set():
                self.refused += 1
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5.0)
            except OSError:
                self.failed += 1
                client.close()
                continue
            for s in (client, upstream):
                s.settimeout(None)
                # The relay must not add Nagle's delay nor merge what the two ends keep apart.
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Connection(client, upstream)
            with self._lock:
                # Closed connections are dropped here, so the list stays as long as the live ones.
                self._connections = [c for c in self._connections if not c.closed]
                self._connections.append(conn)
                self.accepted += 1
            for pump in conn.pumps:
                pump.thread = threading.Thread(
                    target=self._pump, args=(conn, pump), name=f"tcp-meter-{pump.direction}", daemon=True
                )
                pump.thread.start()

    def _pump(self, conn: _Connection, pump: _Pump) -> None:
        counts = self._counts[pump.direction]
        try:
            while not self._stop.is_set():
                try:
                    readable, _, _ = select.select([pump.src], [], [], _POLL)
                except (OSError, ValueError):
                    return
                if not readable:
                    continue
                with self._lock:
                    try:
                        # Non-blocking: only this thread reads src and select said it is readable.
                        data = pump.src.recv(_CHUNK, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        continue
                    except OSError:
                        data = b""
                    if data:
                        counts[0] += len(data)
                        counts[1] += 1
                    else:
                        pump.done = True
                if not data:
                    # Pass the end of stream on, as TCP would: the other direction may still carry data.
                    with contextlib.suppress(OSError):
                        pump.dst.shutdown(socket.SHUT_WR)
                    return
                try:
                    pump.dst.sendall(data)
                except OSError:
                    conn.shutdown()  # the other end is gone: end both directions
                    return
        finally:
            with self._lock:
                pump.done = True
                last = all(p.done for p in conn.pumps) and not conn.closed
                if last:
                    conn.closed = True
            if last:
                conn.close_sockets()  # only now: no thread selects on them any more

    # --- readings ----------------------------------------------------------------------------

    def counters(self, settle: float = _SETTLE) -> Counters:
        """Totals since the start: ``Counters(tx_bytes, tx_chunks, rx_bytes, rx_chunks)``.

        Waits up to ``settle`` seconds until no open direction has unread data, so that bytes a
        client sent just before this call (a process's last messages before it exits) are counted.
        The ``*_packets`` fields of :class:`~etpo.benchmarks.netlab.Counters` hold recv() chunks here.
        """
        deadline = time.monotonic() + settle
        while True:
            with self._lock:
                sources = [p.src for c in self._connections for p in c.pumps if not p.done]
                if not self._pending(sources) or time.monotonic() >= deadline:
                    tx, rx = self._counts["tx"], self._counts["rx"]
                    return Counters(tx[0], tx[1], rx[0], rx[1])
            time.sleep(0.002)

    @staticmethod
    def _pending(sources: list[socket.socket]) -> bool:
        if not sources:
            return False
        try:
            readable, _, _ = select.select(sources, [], [], 0)
        except (OSError, ValueError):
            return True  # a socket closing under us: not settled yet
        return bool(readable)

    @property
    def live_connections(self) -> int:
        with self._lock:
            return sum(1 for c in self._connections if not c.closed)

    # --- cleanup -----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop accepting, end every relayed connection and join the threads. Idempotent."""
        self._stop.set()
        self._acceptor.join(_JOIN)
        self._listener.close()
        with self._lock:
            connections = list(self._connections)
        for conn in connections:
            conn.shutdown()
        for conn in connections:
            for pump in conn.pumps:
                if pump.thread is not None:
                    pump.thread.join(_JOIN)  # the last pump of a connection closes its sockets

    def __enter__(self) -> CountingRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LoopbackLab:
    """The packet benchmark's three hosts on 127.0.0.1, with the sensor's connection metered by a relay.

    The router listens on two free ports: one only the relay connects to (the sensor's), one for
    the observer host. Processes run directly (no namespace), so :meth:`exec_prefix` is empty.
    Use as a context manager or call :meth:`close`.
    """

    wire_mode = "loopback"
    count_unit = "chunks"
    wire_method = (
        "TCP payload bytes through a loopback relay on the sensor's connection, tx + rx "
        "(Zenoh framing, handshake and keep-alives included; no IP/TCP headers, no ACKs; recv() chunks, not packets)"
    )

    def __init__(self) -> None:
        sensor_port = free_port(LOOPBACK)
        observer_port = free_port(LOOPBACK)
        while observer_port == sensor_port:
            observer_port = free_port(LOOPBACK)
        self.router_ports = (sensor_port, observer_port)
        self.relay = CountingRelay((LOOPBACK, sensor_port))

    @property
    def router_listen(self) -> tuple[str, ...]:
        """Endpoints the router listens on: the relay's target, then the observer host's."""
        return tuple(f"tcp/{LOOPBACK}:{p}" for p in self.router_ports)

    def endpoint(self, host: str) -> str:
        """The router endpoint a client on ``host`` connects to (the sensor's goes through the relay)."""
        if host == "sensor":
            return f"tcp/{self.relay.address[0]}:{self.relay.address[1]}"
        if host == "observer":
            return f"tcp/{LOOPBACK}:{self.router_ports[1]}"
        raise ValueError(f"no client endpoint for host {host!r} (expected 'sensor' or 'observer')")

    def exec_prefix(self, host: str) -> list[str]:
        """Empty: every host is this machine's loopback."""
        if host not in HOSTS:
            raise ValueError(f"unknown host {host!r} (expected one of {', '.join(HOSTS)})")
        return []

    def counters(self, host: str = "sensor") -> Counters:
        """The relay's totals (see :meth:`CountingRelay.counters`); only the sensor's connection is metered."""
        if host != "sensor":
            raise ValueError(f"only the sensor's connection is metered, not {host!r}")
        return self.relay.counters()

    def close(self) -> None:
        """Close the relay (its connections and threads). Idempotent."""
        self.relay.close()

    def __enter__(self) -> LoopbackLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
