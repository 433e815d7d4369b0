"""``etpo listen PLANT``: the observer's live estimates as JSON lines, CSV or a Parquet file.

Subscribes to ``etpo/<PLANT>/estimate`` (a plant id, or a pattern such as ``*`` or ``tank-*``)
with the same Zenoh flags as the services, decodes every estimate with the wire decoder and
writes one row per estimate (columns: :mod:`etpo.listen_rows`). A malformed message is counted
and dropped, with one warning line per reason. It stops on Ctrl-C or SIGTERM, after ``--count``
rows, after ``--duration`` seconds, or with ``--until-end`` once every plant it heard from
has ended its session; a summary line goes to stderr.

The Zenoh callback only queues the bytes (it runs on a Zenoh thread); decoding and writing
happen in the main loop.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time
from pathlib import Path

import zenoh

from etpo.listen_rows import EstimateDecoder, columns, plant_keys
from etpo.listen_sinks import CsvSink, JsonLinesSink, ParquetSink, Sink
from etpo.shared.design_file import load_design
from etpo.shared.errors import InputError
from etpo.shared.zenoh_session import add_zenoh_arguments, config_from_args, service_session

__all__ = ["DESCRIPTION", "FORMATS", "add_arguments", "run"]

DESCRIPTION = (
    "Print the observer's live estimates of a plant (or of every plant matching a pattern) as JSON lines or CSV "
    "on stdout, or write them to a Parquet file."
)
FORMATS = ("json", "csv")
#: Messages queued between the Zenoh thread and the main loop; beyond it they are counted as dropped.
_INBOX = 65536
#: Longest the main loop waits for a message before it looks at the stop conditions again.
_POLL = 0.1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", metavar="PLANT", help="plant id, or a pattern: '*' (every plant), 'tank-*'")
    p.add_argument(
        "--format", choices=FORMATS, default=None, help="stdout format: json (one object a line, default) or csv"
    )
    p.add_argument("--parquet", metavar="FILE", help="write the rows to this Parquet file instead of stdout")
    p.add_argument(
        "--design", metavar="FILE", help="design file: name the columns after its states, accept only its estimates"
    )
    p.add_argument("--count", type=int, metavar="N", help="stop after N estimates")
    p.add_argument("--duration", type=float, metavar="SEC", help="stop after SEC seconds")
    p.add_argument(
        "--until-end", action="store_true", help="stop once every plant heard from has ended its sensor session"
    )
    add_zenoh_arguments(p)


def _check(args: argparse.Namespace) -> Path | None:
    if args.count is not None and args.count < 1:
        raise InputError(f"--count must be at least 1, got {args.count}")
    if args.duration is not None and (not math.isfinite(args.duration) or args.duration <= 0):
        raise InputError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.parquet is None:
        return None
    if args.format is not None:
        raise InputError("--parquet writes a file; --format is for stdout: give one of them")
    path = Path(args.parquet)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"--parquet {args.parquet!r}: directory {str(parent)!r} does not exist")
    if path.is_dir():
        raise InputError(f"--parquet {args.parquet!r} is a directory")
    return path


def _sink(args: argparse.Namespace, parquet: Path | None, cols: list[str]) -> Sink:
    if parquet is not None:
        return ParquetSink(parquet, cols)
    if args.format == "csv":
        return CsvSink(sys.stdout, cols)
    return JsonLinesSink(sys.stdout)


def _say(text: str) -> None:
    print(f"etpo listen: {text}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    parquet = _check(args)
    keys = plant_keys(args.plant)
    design = load_design(args.design) if args.design else None
    decoder = EstimateDecoder(
        None if design is None else design.design_id, None if design is None else design.system.state_names
    )
    conf = config_from_args(args)
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=_INBOX)
    overflow = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            overflow[0] += 1

    sink: Sink | None = None
    written = 0
    status: dict[str, str] = {}
    why = "stopped"
    with service_session(conf, "listen's Zenoh session") as (session, stop):
        sub = session.declare_subscriber(keys.estimate, on_sample)
        _say(f"listening on {keys.estimate}")
        deadline = math.inf if args.duration is None else time.monotonic() + args.duration
        try:
            while True:
                if stop.is_set():
                    why = f"stopped by {stop.signal_name or 'a signal'}"
                    break
                if time.monotonic() >= deadline:
                    why = f"--duration {args.duration:g} s reached"
                    break
                try:
                    key, payload = inbox.get(timeout=min(_POLL, max(0.0, deadline - time.monotonic())))
                except queue.Empty:
                    continue
                row, error = decoder.row(key, payload)
                if row is None:
                    assert error is not None
                    if decoder.dropped[error.reason] == 1:
                        _say(f"warning: dropped a malformed estimate on {key} ({error}); further ones are counted")
                    continue
                if sink is None:
                    assert decoder.state_names is not None
                    sink = _sink(args, parquet, columns(decoder.state_names))
                sink.write(row)
                written += 1
                status[row["plant"]] = row["status"]
                if args.count is not None and written >= args.count:
                    why = f"--count {args.count} reached"
                    break
                if args.until_end and all(s == "ended" for s in status.values()):
                    why = "every plant ended its session"
                    break
        finally:
            sub.undeclare()
            if sink is not None:
                sink.close()
    if parquet is not None and sink is None and decoder.state_names is not None:
        sink = ParquetSink(parquet, columns(decoder.state_names))  # no estimate came: an empty, readable file
        sink.close()
    dropped = ", ".join(f"{reason} {n}" for reason, n in sorted(decoder.dropped.items()))
    parts = [
        f"{why}: {written} estimates from {len(status)} plant(s)"
        + (f" written to {parquet}" if parquet is not None and sink is not None else ""),
        f"{decoder.dropped_total} malformed dropped" + (f" ({dropped})" if dropped else ""),
    ]
    if overflow[0]:
        parts.append(f"{overflow[0]} not read in time (dropped)")
    _say("; ".join(parts))
    return 0
