"""``etpo router``: a Zenoh router in a Python process, for networks without ``zenohd``.

A zenoh-python session opened in ``router`` mode routes between its clients (and peers), which
is all the sensor and observer services need. It listens on ``tcp/127.0.0.1:7447`` unless told
otherwise with ``-l`` (repeatable), and can join other routers with ``-e``. It prints one line
per listening endpoint once it is up and runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

from etpo.shared.zenoh_session import add_zenoh_arguments, config_from_args, service_session

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = "Run a Zenoh router (zenoh-python in router mode) until SIGINT/SIGTERM."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser, router=True)


def run(args: argparse.Namespace) -> int:
    conf = config_from_args(args, mode="router")
    with service_session(conf, "router") as (session, stop):
        listen = conf.get_json("listen/endpoints")
        print(f"etpo router: {session.zid()} listening on {listen}", flush=True)
        stop.wait()
    print("etpo router: stopped", file=sys.stderr, flush=True)
    return 0
