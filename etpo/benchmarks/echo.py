"""A raw Zenoh echo process: the floor the latency benchmark compares the observer with.

    python -m etpo.benchmarks.echo -e ENDPOINT

Echoes, all Zenoh clients of the same router as the observer:

- ``bench/ping/callback`` -> ``bench/pong/callback``: the payload is published again from inside
  the subscriber callback (zenoh-python's ``z_pong`` pattern): the stack's floor;
- ``bench/ping/thread`` -> ``bench/pong/thread``: the callback only enqueues the payload and the main
  thread publishes it, which is how the observer service must work (no blocking work in
  callbacks): the floor plus one thread hand-off;
- ``bench/ping/advanced`` -> ``bench/pong/advanced``: as ``thread``, but received by a ``zenoh.ext``
  AdvancedSubscriber with the observer's history and recovery settings (the driver publishes it
  with the sensor's AdvancedPublisher settings): etpo's transport without the observer's work;
- ``bench/ping/same_qos`` -> ``bench/pong/same_qos``: the QoS of the observer's default path,
  echoed from the AdvancedSubscriber's callback on a publisher declared as the observer declares
  its estimate publishers (:func:`etpo.shared.qos.estimate_publisher`): the floor of a lone
  sample handled inline.

Prints ``ready`` once all are declared; runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import queue
import sys

from etpo.shared.qos import estimate_publisher, stream_subscriber
from etpo.shared.shutdown import StopFlag
from etpo.shared.zenoh_session import config_from_args, open_session

__all__ = ["PING", "PONG", "main"]

#: Key prefixes: ``PING + mode`` is echoed on ``PONG + mode`` (``callback``, ``thread``, ``advanced``, ``same_qos``).
PING = "bench/ping/"
PONG = "bench/pong/"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-e", "--connect", required=True, help="router endpoint")
    p.add_argument("--cfg", default=None, help="Zenoh configuration file (JSON5), as the services' --cfg")
    args = p.parse_args(argv)
    flags = argparse.Namespace(
        mode="client", connect=[args.connect], listen=[], cfg=args.cfg, no_multicast_scouting=True
    )
    session = open_session(config_from_args(flags), "echo's Zenoh session")
    handoff: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    try:
        with StopFlag() as stop:
            pong_cb = session.declare_publisher(PONG + "callback")
            pongs = {m: session.declare_publisher(PONG + m) for m in ("thread", "advanced")}
            pong_qos = estimate_publisher(session, PONG + "same_qos")
            subs = [
                session.declare_subscriber(PING + "callback", lambda s: pong_cb.put(s.payload.to_bytes())),
                session.declare_subscriber(PING + "thread", lambda s: handoff.put(("thread", s.payload.to_bytes()))),
                stream_subscriber(
                    session, PING + "advanced", lambda s: handoff.put(("advanced", s.payload.to_bytes()))
                ),
                stream_subscriber(session, PING + "same_qos", lambda s: pong_qos.put(s.payload.to_bytes())),
            ]
            print("ready", flush=True)
            while not stop.is_set():
                try:
                    mode, payload = handoff.get(timeout=0.02)
                except queue.Empty:
                    continue
                pongs[mode].put(payload)
            for sub in subs:
                sub.undeclare()  # the advanced subscriber before the session closes
            pong_cb.undeclare()
            pong_qos.undeclare()
            for pub in pongs.values():
                pub.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
