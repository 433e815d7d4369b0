"""A process that records every estimate the observers publish, for the packet benchmark.

    python -m etpo.benchmarks.recorder -e ENDPOINT --key 'etpo/*/estimate' --out FILE.msgpack

It subscribes (Zenoh client), prints ``ready``, then one line ``ended PLANT-ID`` the first time a
plant's estimate has status ``ended`` (the observer applied the whole session), so the benchmark
knows when a run is over. On SIGINT/SIGTERM it writes ``{key: [payload, ...]}`` (msgpack, in
arrival order) to ``--out``, prints ``wrote FILE``, then closes its session and exits. The
callback only appends the payload and, for an ended estimate, queues the plant id; printing
happens on the main thread.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
from collections import defaultdict
from pathlib import Path

import msgpack
import zenoh

from etpo.shared.keys import plant_id_from_key
from etpo.shared.shutdown import StopFlag
from etpo.shared.wire import EstimateStatus
from etpo.shared.zenoh_session import config_from_args, open_session

__all__ = ["load_recording", "main"]

#: Field index of the status in an estimate message (``etpo.shared.wire.encode_estimate``).
_STATUS_FIELD = 5


class _Recording:
    def __init__(self) -> None:
        self.payloads: defaultdict[str, list[bytes]] = defaultdict(list)
        self.ended: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._seen_end: set[str] = set()
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        with self._lock:
            self.payloads[key].append(data)
        if key in self._seen_end:
            return
        try:
            fields = msgpack.unpackb(data)
            ended = fields[_STATUS_FIELD] == EstimateStatus.ENDED
        except (ValueError, TypeError, IndexError, KeyError, msgpack.UnpackException):
            return  # a malformed estimate is recorded as is and judged by the benchmark's decoder
        if ended:
            self._seen_end.add(key)
            self.ended.put(plant_id_from_key(key) or key)

    def dump(self, path: Path) -> None:
        with self._lock:
            blob = msgpack.packb(dict(self.payloads), use_bin_type=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(blob)
        tmp.replace(path)


def load_recording(path: Path) -> dict[str, list[bytes]]:
    """What :func:`main` wrote: estimate payloads per key expression, in arrival order."""
    return msgpack.unpackb(path.read_bytes(), raw=False)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-e", "--connect", required=True, help="router endpoint")
    p.add_argument("--key", default="etpo/*/estimate")
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args(argv)
    flags = argparse.Namespace(mode="client", connect=[args.connect], listen=[], cfg=None, no_multicast_scouting=True)
    session = open_session(config_from_args(flags), "recorder's Zenoh session")
    rec = _Recording()
    try:
        with StopFlag() as stop:
            sub = session.declare_subscriber(args.key, rec)
            print("ready", flush=True)
            while not stop.is_set():
                try:
                    print(f"ended {rec.ended.get(timeout=0.02)}", flush=True)
                except queue.Empty:
                    continue
            # Written before the Zenoh entities are closed: a close that is slow on a loaded machine
            # must not cost the recording (the benchmark waits a bounded time, then kills).
            rec.dump(args.out)
            print(f"wrote {args.out}", flush=True)
            sub.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
