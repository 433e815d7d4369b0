"""What live telemetry costs the control path: a 400 s three-tank run at 1 ms resolution.

Logs, through :mod:`etpo.shared.telemetry` in ``save`` mode, what the sensor and the observer log in
a dense run: the true state and output (400 001 rows x 3 + 1 series), and the upper, lower and
midpoint estimates (400 001 rows x 9 series), in calls of ``chunk`` rows, plus one event per
``event_every`` plant seconds. Measures the time the caller spent inside the telemetry calls (the
control path's cost), the time until everything was on disk, and the file size. The trajectory
is synthetic: the plant and observer math is not timed (``etpo bench telemetry``).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.event_law import TRIGGER_LOWER, Event
from etpo.shared.plant_file import load_plant_file
from etpo.shared.telemetry import Telemetry, parse_rerun_target

__all__ = ["SERIES", "run_telemetry_cost"]

#: Series each role logs: truth x (3) + y (1); upper, lower and midpoint estimates (3 x 3).
SERIES = {"sensor": 4, "observer": 9}


def _log_role(
    role: str, path: Path, design: Design, ts: np.ndarray, X: np.ndarray, chunk: int, h: float, event_every: float
) -> dict[str, Any]:
    tel = Telemetry(parse_rerun_target(["save", str(path)]), role=role, run_id="bench", design=design)
    time.sleep(0.5)  # let the worker open its file: only the calls are timed below
    Y = X[:, 1:2]
    spent, calls, events = 0.0, 0, 0
    t_start = time.perf_counter()
    next_event = 0.0
    for a in range(0, ts.size, chunk):
        sl = slice(a, a + chunk)
        t0 = time.perf_counter()
        if role == "sensor":
            tel.truth(ts[sl], X[sl], Y[sl])
            while next_event <= ts[sl][-1]:
                ev = Event(events, next_event, Y[int(next_event / h)], TRIGGER_LOWER, 0)
                tel.event(ev, int(next_event) + 1)
                tel.band(ev.t, ev.y / 1.5, ev.y * 1.5)
                next_event += event_every
                events += 1
        else:
            tel.estimate(ts[sl], X[sl] * 1.2, X[sl] * 0.8, X[sl])
        spent += time.perf_counter() - t0
        calls += 1
    tel.close(timeout=120.0)
    total = time.perf_counter() - t_start
    values = SERIES[role] * ts.size
    return {
        "role": role,
        "series": SERIES[role],
        "calls": calls,
        "events": events,
        "caller_s": spent,
        "us_per_call": spent / calls * 1e6,
        "on_disk_s": total,
        "values_per_s": values / total,
        "file_bytes": path.stat().st_size,
        "dropped": int(tel.dropped),
    }


def run_telemetry_cost(
    horizon: float, h: float, chunk: int, event_every: float, progress: Callable[[str], None]
) -> dict[str, Any]:
    """Log a synthetic dense run as the sensor, then as the observer, each to its own ``.rrd`` file.

    Returns
    -------
    dict
        ``horizon``, ``h``, ``chunk``, ``rows_logged`` (time rows), ``roles`` (per role: ``calls``,
        ``caller_s``, ``us_per_call``, ``on_disk_s``, ``values_per_s``, ``file_bytes``, ``dropped``
        and, for the sensor, ``events``) and ``ok`` (nothing dropped).
    """
    pf = load_plant_file(example_plant("three_tank.toml"))
    design = Design(pf.system, pf.scenario, EventLawConfig(0.5, 1.5), [[0.0176], [0.0104], [0.0]])
    ts = np.arange(0.0, horizon + h / 2, h)
    X = 0.1 + 0.05 * np.sin(np.outer(ts, [0.01, 0.02, 0.03]))
    roles = []
    with tempfile.TemporaryDirectory() as tmp:
        for role in SERIES:
            progress(f"telemetry: logging {ts.size} rows as the {role}")
            roles.append(_log_role(role, Path(tmp) / f"{role}.rrd", design, ts, X, chunk, h, event_every))
    return {
        "horizon": horizon,
        "h": h,
        "chunk": chunk,
        "event_every": event_every,
        "rows_logged": int(ts.size),
        "roles": roles,
        "ok": all(r["dropped"] == 0 for r in roles),
    }
