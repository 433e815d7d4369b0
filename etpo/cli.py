"""The ``etpo`` command: a dispatcher that imports only the subcommand it runs.

Each subcommand module provides ``add_arguments(parser)`` and ``run(args) -> int``; ``--version``
is added here to every subcommand's parser. Every
:class:`~etpo.shared.errors.EtpoError` (bad file, bad flag value, infeasible design) becomes one line
on stderr and exit code 2; argparse usage errors are folded into one line as well. A service run
with ``--log-format json`` gets that line as a JSON record of its log (:func:`etpo.shared.logs.log_fatal`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from etpo.shared.errors import EtpoError
from etpo.shared.logs import json_requested, log_fatal

__all__ = ["COMMANDS", "OneLineParser", "main"]

#: command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "design": ("etpo.design_tool.cli_design", "design a certified observer gain (LMI or LP)"),
    "check": ("etpo.design_tool.cli_check", "certify a gain computed elsewhere"),
    "sweep": ("etpo.design_tool.cli_sweep", "design over a range of alpha and tabulate the results"),
    "simulate": ("etpo.design_tool.cli_simulate", "run sensor and observer in one process, no network"),
    "tune": ("etpo.design_tool.cli_tune", "find the event law and parameter with the fewest sends for an accuracy"),
    "fit": ("etpo.design_tool.cli_fit", "fit a model to a measured record and write a plant file with bounds"),
    "reproduce": ("etpo.design_tool.reproduce", "regenerate the paper's tables and figures"),
    "sensor": ("etpo.sensor_service.cli", "run the sensor service (plant + event law, publishes samples)"),
    "observer": ("etpo.observer_service.cli", "run the observer service (subscribes, publishes estimates)"),
    "router": ("etpo.router", "run a Zenoh router (zenoh-python, router mode)"),
    "demo": ("etpo.demo", "router + sensor + observer as three processes on loopback"),
    "keys": ("etpo.keys_cli", "write a plant's stream key (HMAC-SHA256, mode 0600) for --key / --key-dir"),
    "dev-ca": ("etpo.dev_ca", "make a development CA, certificates, passwords and secured Zenoh configs"),
    "bench": ("etpo.bench", "benchmarks: packets, latency, throughput, soak, design, simulate, telemetry"),
    "screenshot": ("etpo.screenshot", "render a dashboard recording to a PNG (needs Xvfb)"),
    "listen": ("etpo.listen", "print live estimates as JSON lines or CSV, or write them to Parquet"),
    "examples": ("etpo.example_files", "list the shipped plant files and records, or copy them (-o DIR)"),
}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are a single line and exit code 2 (a JSON record for a
    service run with ``--log-format json``: :attr:`json_service` names it)."""

    json_service: str | None = None

    def error(self, message: str) -> NoReturn:
        line = f"{message} (see --help)"
        if self.json_service is not None:
            log_fatal(self.json_service, line)
            self.exit(2)
        self.exit(2, f"{self.prog}: error: {line}\n")


def _fail(name: str, message: str, json_log: bool) -> None:
    """The one line that ends ``etpo NAME``: ``etpo NAME: MESSAGE``, or a JSON record of its log."""
    if json_log:
        log_fatal(name, message)
    else:
        print(f"etpo {name}: {message}", file=sys.stderr)


def _top_parser() -> OneLineParser:
    lines = "\n".join(f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items())
    p = OneLineParser(
        prog="etpo",
        description="Event-triggered positive observers.",
        epilog=f"commands:\n{lines}\n\nRun `etpo COMMAND --help` for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("command", nargs="?", choices=list(COMMANDS), metavar="COMMAND")
    return p


def _version_text() -> str:
    from etpo import __version__

    return f"etpo {__version__}"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in COMMANDS:
        top = _top_parser()
        ns = top.parse_args(args[:1])
        if ns.version:
            print(_version_text())
            return 0
        top.print_help()
        return 0 if not args else 2
    name, rest = args[0], args[1:]
    module_name, help_ = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = OneLineParser(prog=f"etpo {name}", description=getattr(module, "DESCRIPTION", help_))
    parser.add_argument("--version", action="version", version=_version_text(), help="print the version and exit")
    module.add_arguments(parser)
    # Services with --log-format json write every stderr line as JSON, their last error too.
    json_log = parser.get_default("log_format") is not None and json_requested(rest)
    if json_log:
        parser.json_service = name
    ns = parser.parse_args(rest)
    try:
        return int(module.run(ns) or 0)
    except EtpoError as exc:
        _fail(name, f"error: {exc}" if not json_log else str(exc), json_log)
        return exc.exit_code
    except KeyboardInterrupt:
        _fail(name, "interrupted", json_log)
        return 130
    except BrokenPipeError:
        # `etpo ... | head` closed our stdout: not an error of ours; silence the flush at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def entry() -> NoReturn:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    entry()
