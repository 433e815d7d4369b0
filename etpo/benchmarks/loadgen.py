"""Load generator of the throughput benchmark: many plants' sensors in one process, as fast as possible.

    python -m etpo.benchmarks.loadgen -e ENDPOINT --design D.toml --prefix tp --plants N --samples M

For each plant ``PREFIX-k`` it declares what a sensor declares (:func:`etpo.benchmarks.feed.declare_sensor_entities`)
and pre-encodes ``M / N`` samples of the design's plant at irregular times (every propagation
step of the observer is a new one, as under an event law), so that publishing costs one
``put`` per sample and the generator outruns the observer. Phases:

1. declare, publish START and the first sample of every plant, print ``warm``;
2. on SIGUSR1: publish the remaining samples round-robin over the plants (congestion control
   BLOCK: a slow observer slows the generator down, nothing is dropped), print one JSON line
   ``{"t_start": ..., "t_sent": ..., "samples": ...}`` (Unix times), then END for every plant;
3. keep the caches served until SIGINT/SIGTERM (the observer may still be catching up).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from etpo.benchmarks.feed import (
    declare_sensor_entities,
    encode_events,
    new_session_id,
    status_payload,
    synthetic_events,
)
from etpo.shared.design_file import load_design
from etpo.shared.shutdown import StopFlag
from etpo.shared.wire import SensorState
from etpo.shared.zenoh_session import config_from_args, open_session

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-e", "--connect", required=True, help="router endpoint")
    p.add_argument("--design", required=True, type=Path)
    p.add_argument("--prefix", default="tp")
    p.add_argument("--plants", type=int, required=True)
    p.add_argument("--samples", type=int, required=True, help="samples in all, over all plants (first ones included)")
    p.add_argument("--cfg", help="Zenoh configuration file (JSON5)")
    args = p.parse_args(argv)
    design = load_design(args.design)
    per_plant = max(2, args.samples // args.plants)
    ids = [f"{args.prefix}-{k}" for k in range(args.plants)]
    sessions = [new_session_id() for _ in ids]
    events = [synthetic_events(design, per_plant, seed=k) for k in range(args.plants)]
    streams = [encode_events(design, sid, evs) for sid, evs in zip(sessions, events, strict=True)]
    horizon = max(evs[-1].t for evs in events) + 1.0
    flags = argparse.Namespace(
        mode="client", connect=[args.connect], listen=[], cfg=args.cfg, no_multicast_scouting=True
    )
    session = open_session(config_from_args(flags), "load generator's Zenoh session")
    entities = []
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
    try:
        with StopFlag() as stop:
            entities = [
                declare_sensor_entities(session, pid, sid, cache=per_plant)
                for pid, sid in zip(ids, sessions, strict=True)
            ]
            for ent, sid, stream in zip(entities, sessions, streams, strict=True):
                ent.status.put(status_payload(design, sid, SensorState.START, -1, 0.0, horizon))
                ent.samples.put(stream[0])
            print("warm", flush=True)
            signal.sigwait({signal.SIGUSR1})
            puts = [ent.samples.put for ent in entities]
            t_start = time.time()
            for k in range(1, per_plant):
                for put, stream in zip(puts, streams, strict=True):
                    put(stream[k])
            t_sent = time.time()
            report = {
                "t_start": t_start,
                "t_sent": t_sent,
                "samples": (per_plant - 1) * args.plants,
                "plants": args.plants,
            }
            print(json.dumps(report), flush=True)
            for ent, sid in zip(entities, sessions, strict=True):
                ent.status.put(status_payload(design, sid, SensorState.END, per_plant - 1, horizon, horizon))
            time.sleep(0.2)  # the ENDs on their way, the sensors leave (their caches stay until stopped)
            for ent in entities:
                ent.leave()
            stop.wait()
    finally:
        for ent in entities:
            ent.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
