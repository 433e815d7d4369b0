"""``etpo router``: a Zenoh router in a Python process, for networks without ``zenohd``.

A zenoh-python session opened in ``router`` mode routes between its clients (and peers), which
is all the sensor and observer services need. It listens on ``tcp/127.0.0.1:7447`` unless told
otherwise with ``-l`` (repeatable), and can join other routers with ``-e`` (waiting
``--connect-retry`` seconds for them). It logs one line with its listening endpoints once it is up
(``--log-level``/``--log-format`` as for the services) and runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import logging

from etpo.shared.logs import add_log_arguments, setup_logging
from etpo.shared.zenoh_session import (
    add_zenoh_arguments,
    config_from_args,
    connect_retry_from_args,
    service_session,
)

__all__ = ["DESCRIPTION", "add_arguments", "run"]

DESCRIPTION = "Run a Zenoh router (zenoh-python in router mode) until SIGINT/SIGTERM."

log = logging.getLogger("etpo.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The Zenoh flags (router mode: no ``--mode``) and the log flags."""
    add_zenoh_arguments(parser, router=True)
    add_log_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Open the router session, log its endpoints, and wait for SIGINT/SIGTERM."""
    setup_logging("router", args.log_level, args.log_format)
    conf = config_from_args(args, mode="router")
    retry = connect_retry_from_args(args)
    with service_session(conf, "router", retry=retry) as (session, stop):
        log.info("%s listening on %s", session.zid(), conf.get_json("listen/endpoints"))
        stop.wait()
    log.info("stopped")
    return 0
