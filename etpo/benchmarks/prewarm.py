"""Start an ``etpo`` command with its imports done, and let it run only when told to.

    python -m etpo.benchmarks.prewarm COMMAND ARGS...

The process imports the command's module (numpy, scipy, zenoh: a second or more of CPU), prints
``warm``, then waits for SIGUSR1 before it runs ``etpo COMMAND ARGS``. The benchmark starts the
next sensor while the current one runs and releases it when the previous measurement is done,
so a process's start-up is never inside a measurement window and never delays one. Before the
signal the process has no Zenoh session and sends nothing.
"""

from __future__ import annotations

import importlib
import signal
import sys

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    from etpo.cli import COMMANDS
    from etpo.cli import main as etpo_main

    if not args or args[0] not in COMMANDS:
        print(f"prewarm: expected an etpo command ({', '.join(COMMANDS)}), got {args[:1]}", file=sys.stderr)
        return 2
    importlib.import_module(COMMANDS[args[0]][0])
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
    print("warm", flush=True)
    signal.sigwait({signal.SIGUSR1})
    return etpo_main(args)


if __name__ == "__main__":
    sys.exit(main())
