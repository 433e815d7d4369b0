"""A TCP proxy whose link fails now and then: every connection is reset, and the link stays
down for a while (tests only).

    python tests/flaky_proxy.py --listen HOST:PORT --target HOST:PORT --every MIN:MAX --down SEC
                                [--seed N] [--max-seconds S]

The link is up for a random time in ``[MIN, MAX]`` seconds (seeded), then every proxied
connection is torn down at once (shut down, then closed with ``SO_LINGER`` 0, what a failing
NAT, firewall or peer restart looks like to TCP) and new connections are refused for ``--down``
seconds; then it is up again. (A *silent* failure -- packets vanish, nothing is torn down --
is detected only after the Zenoh lease: see the frozen-sensor test.) Whatever was in flight
on a reset connection is lost, and a Zenoh client behind it loses its session and reconnects:
the loopback stand-in for a lossy link on which TCP alone cannot hide the loss.

Prints ``flaky_proxy: listening on HOST:PORT`` when ready, ``flaky_proxy: cut at WALL`` and
``flaky_proxy: up at WALL`` (Unix times) for every failure, and stops on SIGTERM/SIGINT or
after ``--max-seconds`` (default 300).
"""

from __future__ import annotations

import argparse
import contextlib
import random
import signal
import socket
import struct
import sys
import threading
import time

__all__ = ["main"]


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while data := src.recv(65536):
            dst.sendall(data)
    except OSError:
        pass
    finally:
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)


def _reset(s: socket.socket) -> None:
    # shutdown() first: close() alone does not end a connection that another thread is blocked
    # reading (the kernel keeps it open until that read returns), so no peer would notice.
    with contextlib.suppress(OSError):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def _range(text: str) -> tuple[float, float]:
    lo, _, hi = text.partition(":")
    try:
        a, b = float(lo), float(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not MIN:MAX seconds") from None
    if not 0 < a <= b:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 < MIN <= MAX")
    return a, b


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="TCP proxy whose link fails at random times")
    p.add_argument("--listen", type=_address, required=True)
    p.add_argument("--target", type=_address, required=True)
    p.add_argument("--every", type=_range, required=True, metavar="MIN:MAX")
    p.add_argument("--down", type=float, required=True, metavar="SEC")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-seconds", type=float, default=300.0)
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    rng = random.Random(args.seed)
    server = socket.create_server(args.listen)
    server.settimeout(0.05)
    print(f"flaky_proxy: listening on {args.listen[0]}:{args.listen[1]}", flush=True)
    deadline = time.monotonic() + args.max_seconds
    live: list[socket.socket] = []
    up_until = time.monotonic() + rng.uniform(*args.every)
    down_until = 0.0
    while not stop.is_set() and time.monotonic() < deadline:
        now = time.monotonic()
        if down_until == 0.0 and now >= up_until:
            for s in live:
                _reset(s)
            live.clear()
            down_until = now + args.down
            print(f"flaky_proxy: cut at {time.time():.3f}", flush=True)
        elif down_until and now >= down_until:
            down_until = 0.0
            up_until = now + rng.uniform(*args.every)
            print(f"flaky_proxy: up at {time.time():.3f}", flush=True)
        try:
            client, _ = server.accept()
        except TimeoutError:
            continue
        if down_until:
            _reset(client)
            continue
        try:
            upstream = socket.create_connection(args.target, timeout=5)
        except OSError:
            _reset(client)
            continue
        for s in (client, upstream):
            s.settimeout(None)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        live += [client, upstream]
        threading.Thread(target=_pump, args=(client, upstream), daemon=True).start()
        threading.Thread(target=_pump, args=(upstream, client), daemon=True).start()
    server.close()
    for s in live:
        _reset(s)
    print("flaky_proxy: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
