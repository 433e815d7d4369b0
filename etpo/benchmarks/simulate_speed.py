"""Wall time of one offline run (:func:`etpo.design_tool.simulation.simulate`): sensor with exact event
times, exact bracket observer, dense traces and metrics.

Targets: the paper's Example 1 over 10 s and the three-tank over 400 s, each under 1 s
(``etpo bench simulate``; the table is :func:`etpo.benchmarks.tables.simulate_speed_text`). Every
matrix here is at most 8 x 8; BLAS runs on one thread (pinned in :mod:`etpo`).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

from etpo.design_tool.simulation import simulate
from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.plant_file import load_plant_file

__all__ = ["CASES", "TARGET_SECONDS", "run_simulate_speed"]

TARGET_SECONDS = 1.0
_EX1 = ("academic.toml", 0.3, [[0.9037], [0.0]])
_TANKS = ("three_tank.toml", 0.5, [[0.0176], [0.0104], [0.0]])
#: (label, (plant file, alpha, gain), simulate() keyword arguments)
CASES: list[tuple[str, tuple[str, float, list[list[float]]], dict[str, str]]] = [
    ("Example 1, 10 s, exact monitor", _EX1, {}),
    ("Example 1, 10 s, sampled monitor h = 1 ms", _EX1, {"monitor": "sampled"}),
    ("three-tank, 400 s, exact monitor", _TANKS, {}),
    ("three-tank, 400 s, sampled monitor h = 1 ms", _TANKS, {"monitor": "sampled"}),
    ("three-tank, 400 s, nonlinear plant", _TANKS, {"plant": "nonlinear"}),
]


def _design(plant_file: str, alpha: float, L: list[list[float]]) -> Design:
    pf = load_plant_file(example_plant(plant_file), warn=False)
    physical = {"three_tank": pf.raw["three_tank"]} if "three_tank" in pf.raw else {}
    return Design(pf.system, pf.scenario, EventLawConfig(alpha, 1.5), L=L, physical=physical)


def run_simulate_speed(repeat: int, progress: Callable[[str], None]) -> dict[str, Any]:
    """Each case once (the first run, with its lazy set-up), then ``repeat`` timed runs.

    Returns
    -------
    dict
        ``repeat``, ``rows`` (``case``, ``events``, ``first_s``, ``median_s``, ``min_s``, ``met``),
        ``slowest_s`` (the worst first or median run), ``target_s`` and ``ok`` (every case met it).
    """
    rows: list[dict[str, Any]] = []
    for label, (plant_file, alpha, L), kwargs in CASES:
        design = _design(plant_file, alpha, L)
        t0 = time.perf_counter()
        result = simulate(design, **kwargs)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            simulate(design, **kwargs)
            runs.append(time.perf_counter() - t0)
        med = statistics.median(runs)
        rows.append(
            {
                "case": label,
                "events": int(result.metrics.events),
                "first_s": first,
                "median_s": med,
                "min_s": min(runs),
                "met": max(first, med) < TARGET_SECONDS,
            }
        )
        progress(f"simulate {label}: first {first:.3f} s, median {med:.3f} s")
    slowest = max(max(r["first_s"], r["median_s"]) for r in rows)
    return {
        "repeat": repeat,
        "rows": rows,
        "slowest_s": slowest,
        "target_s": TARGET_SECONDS,
        "ok": all(r["met"] for r in rows),
    }
