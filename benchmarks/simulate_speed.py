"""Wall time of one offline run (:func:`etpo.design_tool.simulation.simulate`): sensor with exact event
times, exact bracket observer, dense traces and metrics.

Targets: the paper's Example 1 over 10 s and the three-tank over 400 s, each under 1 s.

Usage::

    python benchmarks/simulate_speed.py [--repeat N]

OpenBLAS is limited to one thread before numpy loads: every matrix here is at most 8 x 8, and on
a loaded machine multi-threaded BLAS makes each tiny ``expm`` 10-100x slower (measured: 8 ms
instead of 60 us per 4 x 4 exponential with two busy cores).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from etpo.design_tool.simulation import simulate  # noqa: E402
from etpo.shared.design_file import Design, EventLawConfig  # noqa: E402
from etpo.shared.plant_file import load_plant_file  # noqa: E402

#: (label, plant file, alpha, gain, simulate() keyword arguments)
CASES = [
    ("Example 1, 10 s, exact monitor", "academic.toml", 0.3, [[0.9037], [0.0]], {}),
    ("Example 1, 10 s, sampled monitor h = 1 ms", "academic.toml", 0.3, [[0.9037], [0.0]], {"monitor": "sampled"}),
    ("three-tank, 400 s, exact monitor", "three_tank.toml", 0.5, [[0.0176], [0.0104], [0.0]], {}),
    (
        "three-tank, 400 s, sampled monitor h = 1 ms",
        "three_tank.toml",
        0.5,
        [[0.0176], [0.0104], [0.0]],
        {"monitor": "sampled"},
    ),
    ("three-tank, 400 s, nonlinear plant", "three_tank.toml", 0.5, [[0.0176], [0.0104], [0.0]], {"plant": "nonlinear"}),
]


def _design(plant_file: str, alpha: float, L: list[list[float]]) -> Design:
    pf = load_plant_file(ROOT / "examples" / plant_file, warn=False)
    physical = {"three_tank": pf.raw["three_tank"]} if "three_tank" in pf.raw else {}
    return Design(pf.system, pf.scenario, EventLawConfig(alpha, 1.5), L=L, physical=physical)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5, help="timed runs per case after the first (default 5)")
    args = p.parse_args()
    print(f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}, {args.repeat} repeats, wall time per run")
    print(f"{'case':46s} {'events':>6s} {'first [s]':>10s} {'median [s]':>11s} {'min [s]':>8s}  target")
    worst = 0.0
    for label, plant_file, alpha, L, kwargs in CASES:
        design = _design(plant_file, alpha, L)
        t0 = time.perf_counter()
        result = simulate(design, **kwargs)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            simulate(design, **kwargs)
            runs.append(time.perf_counter() - t0)
        med = statistics.median(runs)
        worst = max(worst, first, med)
        ok = "ok" if max(first, med) < 1.0 else "MISSED (< 1 s)"
        print(f"{label:46s} {result.metrics.events:6d} {first:10.3f} {med:11.3f} {min(runs):8.3f}  {ok}")
    print(f"slowest: {worst:.3f} s")
    return 0 if worst < 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
