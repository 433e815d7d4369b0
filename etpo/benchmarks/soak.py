"""Soak run: many plants for a long plant time through one router on loopback, checked plant by plant.

``etpo bench soak`` starts ``etpo router``, ``observers`` observer processes that split the plants
between them by key expression (``etpo/soak<j>-$*/y``; with one observer, ``etpo/soak$*/y``), and
``sensors`` sensor processes, each hosting its share of the plants (``etpo sensor --plants N
--x0-spread 0.9``: plant k of a sensor starts at ``x0 (1 - 0.9 k / (N - 1))``). The design is the
three-tank plant of ``examples/three_tank.toml`` with a certified gain for alpha = 0.05, beta = 1.05
and an inflow that steps between 160 % and 40 % of its nominal value every 30 s, so every plant
keeps transmitting for the whole horizon (about 50 samples per plant per 600 s).

While it runs, the resident memory and CPU time of every process are sampled every
``sample_every`` wall seconds; at the end every plant is run alone offline and
:func:`etpo.benchmarks.soak_checks.soak_verdict` checks the run against those references.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from etpo.benchmarks.soak_checks import soak_verdict
from etpo.design_tool.design import design_gain, make_design
from etpo.processes import Child, ChildError, etpo_argv, free_port
from etpo.resources import example_plant
from etpo.sensor_service.fleet import fleet_ids, fleet_x0
from etpo.shared.design_file import Design, EventLawConfig, load_design, save_design
from etpo.shared.errors import InputError
from etpo.shared.observer import BracketObserver
from etpo.shared.plant_file import InputSchedule, load_plant_file
from etpo.shared.sensor_core import SampleSource
from etpo.shared.shutdown import StopFlag

__all__ = ["QUICK", "SPREAD", "SoakSettings", "offline_final", "run_soak", "soak_design"]

SPREAD = 0.9
#: The inflow steps every STEP seconds between HIGH and LOW times its nominal value.
STEP, HIGH, LOW = 30.0, 1.6, 0.4


@dataclass(frozen=True)
class SoakSettings:
    """What ``etpo bench soak`` runs (the defaults are the full soak; ``QUICK`` the CI smoke run).

    Attributes
    ----------
    plants : int
        Plants in all, split between the sensors.
    horizon : float
        Plant seconds.
    speed : float
        Plant seconds per wall second (0: as fast as possible).
    sensors, observers : int
        Sensor processes; observer processes (1, or one per sensor).
    publish_rate : float
        Observer grid estimates per plant second.
    cache : int
        Publisher cache per plant.
    sample_every : float
        Wall seconds between memory samples.
    warmup : float
        Fraction of the run before memory growth is counted.
    rss_growth_mb : float
        Allowed growth per process after the warm-up.
    jobs : int
        Worker processes for the offline references.
    """

    plants: int = 1000
    horizon: float = 600.0
    speed: float = 1.0
    sensors: int = 2
    observers: int = 2
    publish_rate: float = 1.0
    cache: int = 200
    sample_every: float = 5.0
    warmup: float = 0.2
    rss_growth_mb: float = 32.0
    jobs: int = 2

    def __post_init__(self) -> None:
        if self.observers not in (1, self.sensors):
            raise InputError(f"--observers {self.observers}: must be 1 or equal to --sensors ({self.sensors})")
        if self.plants < self.sensors:
            raise InputError(f"--plants {self.plants}: must be at least --sensors ({self.sensors})")
        if not 0 <= self.warmup < 1:
            raise InputError(f"--warmup {self.warmup:g}: must be a fraction in [0, 1)")
        if self.speed < 0 or not math.isfinite(self.speed):
            raise InputError(f"--speed {self.speed:g}: must be >= 0 (0: as fast as possible)")


#: The CI smoke run (``--quick``): 50 plants, 60 plant seconds as fast as possible, two sensors and two
#: observers, memory sampled every wall second, the offline references in one worker.
QUICK = SoakSettings(plants=50, horizon=60.0, speed=0.0, sample_every=1.0, jobs=1)


def soak_design(horizon: float) -> Design:
    """The three tanks with a certified gain for alpha 0.05 and a square-wave inflow."""
    pf = load_plant_file(example_plant("three_tank.toml"), warn=False)
    law = EventLawConfig(alpha=0.05, beta=1.05)
    design = make_design(pf, law, design_gain(pf.system, law, method="lp"))
    u0 = design.scenario.input.values[0]
    times = np.arange(0.0, horizon, STEP)
    values = np.array([u0 * (HIGH if k % 2 == 0 else LOW) for k in range(len(times))])
    scenario = design.scenario.with_overrides(horizon=horizon)
    return design.with_scenario(replace(scenario, input=InputSchedule(times, values)))


def offline_final(args: tuple[str, int, int]) -> tuple[list[float], list[float], int]:
    """Final bracket and sample count of plant ``k`` of ``n`` (design file ``path``) run alone.

    Runs in a worker process of the offline-reference pool; ``args`` is ``(path, k, n)``.
    """
    path, k, n = args
    design = load_design(path)
    source = SampleSource(design, x0=fleet_x0(design.scenario.x0, k, n, SPREAD))
    obs = BracketObserver(design)
    count = 0
    for ev in source:
        obs.apply(ev.t, ev.y)
        count += 1
    obs.advance(design.scenario.horizon)
    est = obs.estimate()
    return [float(v) for v in est.upper], [float(v) for v in est.lower], count


class _Sampler:
    """RSS and CPU time of the children, every ``every`` wall seconds."""

    def __init__(self, children: list[Child], every: float) -> None:
        self.every = every
        self.rows: list[dict[str, Any]] = []
        self._procs = {c.name: psutil.Process(c.pid) for c in children}
        self._next = 0.0

    def poll(self, elapsed: float) -> None:
        if elapsed < self._next:
            return
        self._next = elapsed + self.every
        row: dict[str, Any] = {"t": round(elapsed, 2)}
        for name, p in self._procs.items():
            try:
                cpu, rss = p.cpu_times(), p.memory_info().rss
            except psutil.Error:
                rss = 0
            # An exited child (a zombie until it is reaped) reports 0: no sample.
            row[name] = (rss / 2**20, cpu.user + cpu.system) if rss else None
        self.rows.append(row)

    def memory(self, warmup_until: float) -> dict[str, dict[str, float]]:
        out = {}
        for name in self._procs:
            series = [(r["t"], r[name]) for r in self.rows if r.get(name) is not None]
            if not series:
                continue
            after = [v for t, v in series if t >= warmup_until] or [series[-1][1]]
            rss = [v[0] for _, v in series]
            out[name] = {
                "rss_start_mb": round(rss[0], 1),
                "rss_after_warmup_mb": round(after[0][0], 1),
                "rss_end_mb": round(rss[-1], 1),
                "rss_max_mb": round(max(rss), 1),
                "growth_after_warmup_mb": round(rss[-1] - after[0][0], 1),
                "cpu_s": round(series[-1][1][1], 1),
            }
        return out


def _run_services(
    s: SoakSettings, design_path: Path, out: Path, counts: list[int], bases: list[str], patterns: list[str]
) -> tuple[float, _Sampler]:
    """Router, observers, then sensors; waits for the sensors to finish. Returns their wall time."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    children: list[Child] = []
    with StopFlag() as stop:
        try:
            router = Child("router", etpo_argv("router", "-l", endpoint, "--no-multicast-scouting"), out / "router.log")
            children.append(router)
            router.wait_for_line("listening on", 30, stop)
            observers = []
            for i, pattern in enumerate(patterns):
                o = Child(
                    f"observer{i}",
                    etpo_argv("observer", str(design_path), *client, "--plants", pattern, "--publish-rate",
                              str(s.publish_rate), "--max-plants", str(s.plants),
                              "--summary", str(out / f"observer{i}.json")),
                    out / f"observer{i}.log",
                )  # fmt: skip
                children.append(o)
                observers.append(o)
            for o in observers:
                o.wait_for_line("following ", 60, stop)
            sensors = []
            for j, (base, n) in enumerate(zip(bases, counts, strict=True)):
                c = Child(
                    f"sensor{j}",
                    etpo_argv("sensor", str(design_path), *client, "--plant-id", base, "--plants", str(n),
                              "--x0-spread", str(SPREAD), "--speed", str(s.speed), "--cache", str(s.cache),
                              "--linger", "3", "--summary", str(out / f"sensor{j}.json")),
                    out / f"sensor{j}.log",
                )  # fmt: skip
                children.append(c)
                sensors.append(c)
            sampler = _Sampler(children, s.sample_every)
            run_started = time.monotonic()
            expected_wall = s.horizon / s.speed if s.speed > 0 else 0.0
            budget = expected_wall * 1.5 + 600.0
            while any(c.proc.poll() is None for c in sensors):
                sampler.poll(time.monotonic() - run_started)
                if stop.wait(0.5) or time.monotonic() - run_started > budget:
                    raise ChildError(f"soak interrupted or over its time budget of {budget:.0f} s (logs in {out})")
            sampler.poll(math.inf)  # a last sample at the end
            run_wall = time.monotonic() - run_started
            for c in sensors:
                if c.proc.returncode != 0:
                    raise ChildError(f"{c.name} failed with exit code {c.proc.returncode}: {c.tail()}")
            time.sleep(2.0)  # the last estimates and the END statuses reach the observers
            for o in observers:
                o.stop()
        finally:
            for c in reversed(children):
                c.stop()
    return run_wall, sampler


def run_soak(s: SoakSettings, out: Path, progress: Callable[[str], None]) -> dict[str, Any]:
    """Run the soak with its processes' logs and summaries in ``out``; the report, also in ``out/soak.json``.

    Returns
    -------
    dict
        ``config``, the run's totals (``samples_sent``, ``samples_per_plant``, ``payload_bytes``,
        ``estimates_published``, ``lost``, ``worst_final_diff``, ...), ``memory`` per process,
        ``memory_samples``, ``checks``, ``problems`` and ``ok`` (every check passed).

    Raises
    ------
    ChildError
        A process failed to start or a sensor failed, or the run was interrupted or over its budget.
    """
    started = time.monotonic()
    design = soak_design(s.horizon)
    design_path = out / "design.toml"
    save_design(design, design_path)
    counts = [s.plants // s.sensors + (1 if j < s.plants % s.sensors else 0) for j in range(s.sensors)]
    bases = [f"soak{j}" for j in range(s.sensors)]
    patterns = ["etpo/soak$*/y"] if s.observers == 1 else [f"etpo/{b}-$*/y" for b in bases]
    progress(f"soak: {s.plants} plants x {s.horizon:g} s through {s.sensors} sensor(s) and {s.observers} observer(s)")
    run_wall, sampler = _run_services(s, design_path, out, counts, bases, patterns)
    sensor_sums = [json.loads((out / f"sensor{j}.json").read_text()) for j in range(s.sensors)]
    observer_sums = [json.loads((out / f"observer{i}.json").read_text()) for i in range(len(patterns))]
    ids = [pid for base, n in zip(bases, counts, strict=True) for pid in fleet_ids(base, n)]
    progress(f"soak: services done in {run_wall:.1f} s; offline references for {len(ids)} plants")
    t_ref = time.monotonic()
    jobs = [(str(design_path), k, n) for n in counts for k in range(n)]
    with ProcessPoolExecutor(max_workers=s.jobs) as pool:
        refs = list(pool.map(offline_final, jobs, chunksize=16))
    ref_seconds = time.monotonic() - t_ref
    memory = sampler.memory(s.warmup * run_wall)
    verdict = soak_verdict(ids, sensor_sums, observer_sums, refs, memory, s.rss_growth_mb)
    sent = {pid: p for summ in sensor_sums for pid, p in summ["plants"].items()}
    per_plant = [sent[pid]["samples_sent"] for pid in ids]
    followed = [p for summ in observer_sums for p in summ["plants"].values()]
    report = {
        "config": asdict(s) | {"design_id": design.design_id},
        "run_wall_s": round(run_wall, 1),
        "total_wall_s": round(time.monotonic() - started, 1),
        "samples_sent": sum(summ["samples_sent"] for summ in sensor_sums),
        "samples_per_plant": {
            "min": min(per_plant),
            "mean": round(sum(per_plant) / len(per_plant), 1),
            "max": max(per_plant),
        },
        "payload_bytes": sum(summ["payload_bytes"] for summ in sensor_sums),
        "periodic_equivalent_1s": sum(summ["periodic_equivalent"] for summ in sensor_sums),
        "sensor_max_lag_s": max(summ["max_lag_s"] for summ in sensor_sums),
        "estimates_published": sum(p["estimates_published"] for p in followed),
        "lost": verdict["lost"],
        "worst_final_diff": verdict["worst_final_diff"],
        "offline_reference_s": round(ref_seconds, 1),
        "memory": memory,
        "memory_samples": sampler.rows,
        "checks": verdict["checks"],
        "problems": verdict["problems"],
        "ok": verdict["ok"],
    }
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
