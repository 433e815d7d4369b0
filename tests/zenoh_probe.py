"""A raw Zenoh publisher, subscriber or estimate watcher process for network tests.

    python tests/zenoh_probe.py pub -e ENDPOINT --key K --count N --interval S
    python tests/zenoh_probe.py sub -e ENDPOINT --key K --count N --timeout S
    python tests/zenoh_probe.py estimates -e ENDPOINT --key etpo/ID/estimate --count 0 --until-t T

``pub`` is an AdvancedPublisher with a cache of every sample and miss detection, as the sensor
uses; it prints ``publishing``, publishes ``N`` 8-byte sequence numbers with reliable, blocking
publication (a subscriber that joins late gets the first ones from the cache), then keeps the
session open for ``--linger`` seconds so late recoveries are answered.

``sub`` is an AdvancedSubscriber with history and heartbeat recovery; it prints ``ready`` once
declared, then one JSON line when ``N`` samples arrived or ``--timeout`` passed:
``{"received": [...], "missed": M, "token": ["alive", "gone", ...]}`` (the publisher's
liveliness token as the subscriber saw it, with ``--token KEY`` on both).

``estimates`` follows an observer's estimates; once the observer says ``ended``, or its estimate
reaches plant time ``--until-t`` without a guarantee to wait for (or at ``--timeout``, or on
SIGTERM), it prints ``{"changes": [[wall_s, plant_t, status], ...], "last": [...]}``: each
change of status, and the last estimate.

All are clients of one router (``-e``), configured by ``--cfg FILE.json5`` if given (TLS).
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import threading
import time

import msgpack
import zenoh
from zenoh import ext

from etpo.shared.wire import EstimateStatus

__all__ = ["main"]


def _config(endpoint: str, lease_ms: int | None = None, cfg: str | None = None) -> zenoh.Config:
    conf = zenoh.Config.from_file(cfg) if cfg else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if lease_ms is not None:
        # The router drops this session when nothing arrives for lease_ms (default 10 s).
        conf.insert_json5("transport/link/tx/lease", str(lease_ms))
    return conf


def _pub(args: argparse.Namespace) -> int:
    session = zenoh.open(_config(args.connect, args.lease_ms, args.cfg))
    pub = ext.declare_advanced_publisher(
        session,
        args.key,
        cache=ext.CacheConfig(max_samples=args.count),
        sample_miss_detection=ext.MissDetectionConfig(heartbeat=0.5),
        publisher_detection=True,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    token = session.liveliness().declare_token(args.token) if args.token else None
    try:
        print("publishing", flush=True)
        for i in range(args.count):
            pub.put(struct.pack("<Q", i))
            time.sleep(args.interval)
        print("published", args.count, flush=True)
        time.sleep(args.linger)
    finally:
        if token is not None:
            token.undeclare()
        pub.undeclare()
        session.close()
    return 0


def _sub(args: argparse.Namespace) -> int:
    session = zenoh.open(_config(args.connect, cfg=args.cfg))
    received: list[int] = []
    missed = [0]
    lock = threading.Lock()
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        (seq,) = struct.unpack("<Q", sample.payload.to_bytes())
        with lock:
            received.append(seq)
            if len(received) >= args.count:
                done.set()

    def on_miss(miss: ext.Miss) -> None:
        with lock:
            missed[0] += miss.nb

    sub = ext.declare_advanced_subscriber(
        session,
        args.key,
        on_sample,
        history=ext.HistoryConfig(detect_late_publishers=True),
        recovery=ext.RecoveryConfig(heartbeat=True),
    )
    listener = sub.sample_miss_listener(on_miss)
    token_events: list[str] = []

    def on_token(sample: zenoh.Sample) -> None:
        with lock:
            token_events.append("alive" if sample.kind == zenoh.SampleKind.PUT else "gone")

    watch = session.liveliness().declare_subscriber(args.token, on_token, history=True) if args.token else None
    try:
        print("ready", flush=True)
        done.wait(args.timeout)
        with lock:
            print(json.dumps({"received": received, "missed": missed[0], "token": token_events}), flush=True)
    finally:
        if watch is not None:
            watch.undeclare()
        listener.undeclare()
        sub.undeclare()
        session.close()
    return 0


def _estimates(args: argparse.Namespace) -> int:
    """Print the observer's status changes on ``args.key`` once its estimate is final."""
    session = zenoh.open(_config(args.connect, cfg=args.cfg))
    start = time.monotonic()
    changes: list[list] = []
    last: list = []
    lock = threading.Lock()
    done = threading.Event()

    def on_estimate(sample: zenoh.Sample) -> None:
        try:
            fields = msgpack.unpackb(sample.payload.to_bytes())
            label = EstimateStatus(fields[5]).label
            t = float(fields[4])
        except (ValueError, TypeError, IndexError, msgpack.UnpackException):
            return
        with lock:
            last[:] = [round(time.monotonic() - start, 3), t, label]
            if not changes or changes[-1][2] != label:
                changes.append(list(last))
            # Final: the sensor ended its session, or the horizon is reached without a guarantee
            # to wait for (a guaranteed estimate at the horizon still awaits the sensor's end, and an
            # unproven one the attestation or END that covers it).
            pending = ("guaranteed", "unproven")
            if label == "ended" or (args.until_t is not None and t >= args.until_t and label not in pending):
                done.set()

    sub = session.declare_subscriber(args.key, on_estimate)
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        print("ready", flush=True)
        done.wait(args.timeout)
        with lock:
            print(json.dumps({"changes": changes, "last": last}), flush=True)
    finally:
        sub.undeclare()
        session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("role", choices=("pub", "sub", "estimates"))
    p.add_argument("-e", "--connect", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--interval", type=float, default=0.01)
    p.add_argument("--linger", type=float, default=3.0)
    p.add_argument("--timeout", type=float, default=30.0)
    p.add_argument("--lease-ms", type=int, default=None)
    p.add_argument("--cfg", default=None, help="base Zenoh configuration (JSON5), e.g. a TLS client's")
    p.add_argument("--until-t", type=float, default=None, help="estimates: also stop at plant time T")
    p.add_argument("--token", default=None, help="pub: hold this liveliness token; sub: report its changes")
    args = p.parse_args(argv)
    return {"pub": _pub, "sub": _sub, "estimates": _estimates}[args.role](args)


if __name__ == "__main__":
    sys.exit(main())
