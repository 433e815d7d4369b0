"""Small statistics for the benchmarks: percentiles, a straight-line fit, CPU and memory of a process."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["LineFit", "Percentiles", "ProcessUsage", "fit_line", "percentiles", "process_usage"]


@dataclass(frozen=True)
class Percentiles:
    """Percentiles of a sample of durations, in microseconds."""

    count: int
    p50: float
    p90: float
    p99: float
    mean: float
    min: float
    max: float

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def percentiles(values_us: Sequence[float]) -> Percentiles:
    """p50/p90/p99 (linear interpolation between order statistics), mean, min and max.

    Raises
    ------
    ValueError
        For an empty sample.
    """
    v = np.asarray(values_us, dtype=float)
    if v.size == 0:
        raise ValueError("no values")
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    return Percentiles(int(v.size), float(p50), float(p90), float(p99), float(v.mean()), float(v.min()), float(v.max()))


@dataclass(frozen=True)
class LineFit:
    """``y = intercept + slope x`` by least squares, with the coefficient of determination."""

    intercept: float
    slope: float
    r2: float
    points: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def fit_line(x: Sequence[float], y: Sequence[float]) -> LineFit | None:
    """Least-squares line through ``(x, y)``; None with fewer than two distinct ``x``."""
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if xa.size < 2 or np.ptp(xa) == 0:
        return None
    slope, intercept = np.polyfit(xa, ya, 1)
    resid = ya - (intercept + slope * xa)
    ss_tot = float(np.sum((ya - ya.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else 1.0
    return LineFit(float(intercept), float(slope), r2, int(xa.size))


@dataclass(frozen=True)
class ProcessUsage:
    """CPU seconds (user + system) and resident memory of a process, from ``/proc/PID``."""

    cpu_seconds: float
    rss_bytes: int
    peak_rss_bytes: int


def process_usage(pid: int) -> ProcessUsage:
    """Read ``/proc/PID/stat`` (utime + stime) and ``/proc/PID/status`` (VmRSS, VmHWM).

    Raises
    ------
    OSError
        If the process is gone.
    """
    stat = Path(f"/proc/{pid}/stat").read_text()
    # Fields after the command name (which may contain spaces) start after the last ')'.
    fields = stat[stat.rindex(")") + 2 :].split()
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12])) / ticks
    rss = peak = 0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) * 1024
        elif line.startswith("VmHWM:"):
            peak = int(line.split()[1]) * 1024
    return ProcessUsage(cpu, rss, peak)
