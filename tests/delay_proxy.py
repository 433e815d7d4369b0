"""A TCP proxy that delays every byte by a fixed time in both directions (tests only).

This kernel has no netem, so delay is added in user space: each chunk read from one side is
written to the other ``--delay-ms`` later, in order. Zenoh reconnects, so every accepted
connection is proxied on its own pair of threads.

    python tests/delay_proxy.py --listen HOST:PORT --target HOST:PORT --delay-ms MS [--max-seconds S]

Prints ``delay_proxy: listening on HOST:PORT`` when ready; stops on SIGTERM/SIGINT or after
``--max-seconds`` (default 600), so a forgotten proxy never runs for ever.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import signal
import socket
import sys
import threading
import time

__all__ = ["main"]


def _pump(src: socket.socket, dst: socket.socket, delay_s: float, stop: threading.Event) -> None:
    """Copy src -> dst, each chunk released ``delay_s`` after it was read."""
    pending: collections.deque[tuple[float, bytes]] = collections.deque()
    ready = threading.Condition()
    eof = threading.Event()

    def reader() -> None:
        try:
            while not stop.is_set():
                data = src.recv(65536)
                if not data:
                    break
                with ready:
                    pending.append((time.monotonic() + delay_s, data))
                    ready.notify()
        except OSError:
            pass
        finally:
            eof.set()
            with ready:
                ready.notify()

    threading.Thread(target=reader, daemon=True).start()
    try:
        while not stop.is_set():
            with ready:
                while not pending and not eof.is_set() and not stop.is_set():
                    ready.wait(0.5)
                if not pending:
                    if eof.is_set():
                        break
                    continue
                due, data = pending.popleft()
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="TCP proxy adding a fixed delay in both directions")
    p.add_argument("--listen", type=_address, required=True)
    p.add_argument("--target", type=_address, required=True)
    p.add_argument("--delay-ms", type=float, required=True)
    p.add_argument("--max-seconds", type=float, default=600.0)
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    server = socket.create_server(args.listen, reuse_port=False)
    server.settimeout(0.2)
    print(f"delay_proxy: listening on {args.listen[0]}:{args.listen[1]}", flush=True)
    deadline = time.monotonic() + args.max_seconds
    delay_s = args.delay_ms / 1000.0
    connections = 0
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            client, _ = server.accept()
        except TimeoutError:
            continue
        try:
            upstream = socket.create_connection(args.target, timeout=5)
        except OSError:
            client.close()
            continue
        connections += 1
        for s in (client, upstream):
            s.settimeout(None)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=_pump, args=(client, upstream, delay_s, stop), daemon=True).start()
        threading.Thread(target=_pump, args=(upstream, client, delay_s, stop), daemon=True).start()
    server.close()
    print(f"delay_proxy: stopped after {connections} connection(s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
