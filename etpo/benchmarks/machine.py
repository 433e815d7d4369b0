"""What a benchmark ran on: cores, CPU model, load, versions and the date (for the report)."""

from __future__ import annotations

import os
import platform
import shlex
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["command_line", "machine_info"]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_info() -> dict[str, Any]:
    """Cores, CPU model, load averages, kernel, Python and Zenoh versions, and the UTC date."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "nproc": os.cpu_count(),
        "cpu_model": _cpu_model(),
        "load_average": [round(v, 2) for v in load],
        "kernel": platform.release(),
        "python": platform.python_version(),
        "eclipse_zenoh": _version("eclipse-zenoh"),
        "numpy": _version("numpy"),
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
    }


def command_line() -> str:
    """The command as typed (``etpo bench ...`` for the console script)."""
    argv = list(sys.argv)
    if not argv:
        return "etpo"
    head = "python -m etpo" if argv[0].endswith("__main__.py") else "etpo" if Path(argv[0]).name == "etpo" else argv[0]
    return " ".join([head, *(shlex.quote(a) for a in argv[1:])])
