"""What live telemetry costs the control path: a 400 s three-tank run at 1 ms resolution.

Logs, through :mod:`etpo.shared.telemetry` in ``save`` mode, what the sensor and the observer log in
a dense run: the true state and output (400 001 rows x 3 + 1 series), and the upper, lower and
midpoint estimates (400 001 rows x 9 series), in calls of ``--chunk`` rows, plus one event per
``--event-every`` seconds. Prints the time the caller spent inside the telemetry calls (the
control path's cost), the time until everything was on disk, the rows per second, and the file
size. The numbers are synthetic-trajectory numbers: the plant and observer math is not timed.

Usage::

    python benchmarks/telemetry_cost.py [--horizon 400] [--h 0.001] [--chunk 1000]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from etpo.shared.design_file import Design, EventLawConfig  # noqa: E402
from etpo.shared.event_law import TRIGGER_LOWER, Event  # noqa: E402
from etpo.shared.plant_file import load_plant_file  # noqa: E402
from etpo.shared.telemetry import Telemetry, parse_rerun_target  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--horizon", type=float, default=400.0)
    p.add_argument("--h", type=float, default=1e-3)
    p.add_argument("--chunk", type=int, default=1000, help="rows per telemetry call")
    p.add_argument("--event-every", type=float, default=5.0, help="plant seconds between events")
    args = p.parse_args()

    pf = load_plant_file(ROOT / "examples" / "three_tank.toml")
    design = Design(pf.system, pf.scenario, EventLawConfig(0.5, 1.5), [[0.0176], [0.0104], [0.0]])
    ts = np.arange(0.0, args.horizon + args.h / 2, args.h)
    k = ts.size
    X = 0.1 + 0.05 * np.sin(np.outer(ts, [0.01, 0.02, 0.03]))
    Y = X[:, 1:2]
    n_events = int(args.horizon / args.event_every)

    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for role in ("sensor", "observer"):
            path = Path(tmp) / f"{role}.rrd"
            tel = Telemetry(parse_rerun_target(["save", str(path)]), role=role, run_id="bench", design=design)
            time.sleep(0.5)  # let the worker open its file: only the calls are timed below
            spent = 0.0
            t_start = time.perf_counter()
            next_event, seq = 0.0, 0
            for a in range(0, k, args.chunk):
                sl = slice(a, a + args.chunk)
                t0 = time.perf_counter()
                if role == "sensor":
                    tel.truth(ts[sl], X[sl], Y[sl])
                    while next_event <= ts[sl][-1]:
                        ev = Event(seq, next_event, Y[int(next_event / args.h)], TRIGGER_LOWER, 0)
                        tel.event(ev, int(next_event) + 1)
                        tel.band(ev.t, ev.y / 1.5, ev.y * 1.5)
                        next_event += args.event_every
                        seq += 1
                else:
                    tel.estimate(ts[sl], X[sl] * 1.2, X[sl] * 0.8, X[sl])
                spent += time.perf_counter() - t0
            tel.close(timeout=120.0)
            total = time.perf_counter() - t_start
            series = 4 if role == "sensor" else 9
            results[role] = (spent, total, series, path.stat().st_size, tel.dropped)
    print(f"telemetry cost, {args.horizon:g} s at h = {args.h:g} s ({k} rows), {args.chunk} rows per call")
    for role, (spent, total, series, size, dropped) in results.items():
        print(
            f"  {role:<8}  {series} series x {k} rows: caller {spent * 1e3:8.1f} ms in calls "
            f"({spent / max(1, k // args.chunk) * 1e6:6.1f} us/call), on disk after {total:6.2f} s "
            f"({series * k / total / 1e6:5.2f} M values/s), file {size / 2**20:6.1f} MiB, dropped {dropped}"
        )
    print(f"  events: {n_events}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
