"""One side of a run (sensor or observer) logging to Rerun from its own process, for the tests.

``python tests/_telemetry_writer.py ROLE RUN_ID LOGGED.npz MODE [ARG]`` runs the academic example
with the project's own plant simulation, event law and observer, logs what a service would log
through :mod:`etpo.shared.telemetry`, and saves exactly what it logged to ``LOGGED.npz`` so a test can
compare the recording with it. The observer recomputes the sensor's events (they are
deterministic) instead of receiving them over Zenoh: only the telemetry is under test here.
"""

from __future__ import annotations

import sys

import numpy as np

from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.event_law import band
from etpo.shared.observer import BracketObserver
from etpo.shared.plant_file import load_plant_file
from etpo.shared.sensor_core import SampleSource
from etpo.shared.telemetry import open_telemetry, parse_rerun_target

H = 1e-3  # dense-trace resolution (plant seconds)
PERIOD = 0.1  # the periodic baseline the event count is compared with
CHUNK = 250  # truth rows per call, as a sensor streaming its trajectory would


def academic_design() -> Design:
    """The paper's Example 1 with a gain that keeps ``A - L C`` Metzler (``L >= 0``)."""
    pf = load_plant_file(example_plant("academic.toml"))
    return Design(pf.system, pf.scenario, EventLawConfig(alpha=0.3, beta=1.5), [[0.5], [0.0]])


def periodic_count(t: float) -> int:
    """Samples a periodic sensor (one at 0, then every PERIOD) has sent by plant time ``t``."""
    return int(np.floor(t / PERIOD + 1e-9)) + 1


def run_sensor(tel: object, design: Design) -> dict[str, np.ndarray]:
    src = SampleSource(design)
    ts, X, Y = src.trajectory(H)
    events = list(src)
    ev_t = np.array([e.t for e in events])
    ev_y = np.array([e.y for e in events])
    cursor = 0
    for ev in events:  # interleave truth and events in plant-time order, like the live sensor
        while cursor < ts.size and ts[cursor] <= ev.t:
            tel.truth(ts[cursor : cursor + CHUNK], X[cursor : cursor + CHUNK], Y[cursor : cursor + CHUNK])
            cursor += CHUNK
        tel.event(ev, periodic_count(ev.t))
        lo, hi = band(design.law, ev.y)
        tel.band([ev.t], lo[None, :], hi[None, :])
    while cursor < ts.size:
        tel.truth(ts[cursor : cursor + CHUNK], X[cursor : cursor + CHUNK], Y[cursor : cursor + CHUNK])
        cursor += CHUNK
    tel.finish(src.horizon, periodic_count(src.horizon))
    return {"t": ts, "X": X, "Y": Y, "ev_t": ev_t, "ev_y": ev_y}


def run_observer(tel: object, design: Design) -> dict[str, np.ndarray]:
    events = list(SampleSource(design))
    obs = BracketObserver(design)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def dense(t_end: float) -> None:
        ts, U, Lo = obs.estimates_on_grid(t_end, H)
        tel.estimate(ts, U, Lo, 0.5 * (U + Lo))
        parts.append((ts, U, Lo))

    for k, ev in enumerate(events):
        dense(ev.t)
        obs.apply(ev.t, ev.y)
        est = obs.estimate()
        tel.estimate(est.t, est.upper, est.lower, est.midpoint)
        parts.append((np.array([est.t]), est.upper[None, :], est.lower[None, :]))
        tel.received(ev, k + 1, 0)
        tel.status(ev.t, "guaranteed")
    horizon = design.scenario.horizon
    dense(horizon)
    if parts[-1][0][-1] < horizon:  # the grid stops short of the horizon by less than H
        est = obs.estimate(horizon)
        tel.estimate(horizon, est.upper, est.lower, est.midpoint)
        parts.append((np.array([horizon]), est.upper[None, :], est.lower[None, :]))
    return {
        "est_t": np.concatenate([p[0] for p in parts]),
        "upper": np.vstack([p[1] for p in parts]),
        "lower": np.vstack([p[2] for p in parts]),
        "n_received": np.array(len(events)),
    }


def main(argv: list[str]) -> int:
    role, run_id, out, *target = argv
    design = academic_design()
    tel = open_telemetry(parse_rerun_target(target), role=role, run_id=run_id, design=design)
    logged = run_sensor(tel, design) if role == "sensor" else run_observer(tel, design)
    tel.close()
    np.savez(out, horizon=design.scenario.horizon, dropped=tel.dropped, degraded=tel.degraded, **logged)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
