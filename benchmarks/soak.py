"""Soak run: many plants for a long plant time through one router on loopback, checked plant by plant.

    python benchmarks/soak.py [--plants 1000] [--horizon 600] [--speed 1] [--sensors 2] [--observers 2]
                              [--publish-rate 1] [--rss-growth-mb 32] [--out DIR] [--jobs 2]

Starts ``etpo router``, ``--observers`` observer processes that split the plants between them
by key expression (``etpo/soak<j>-$*/y``; with one observer, ``etpo/soak$*/y``), and
``--sensors`` sensor processes, each hosting its share of the plants (``etpo sensor --plants
N --x0-spread 0.9``: plant k of a sensor starts at ``x0 (1 - 0.9 k / (N - 1))``). The design is
the three-tank plant of ``examples/three_tank.toml`` with a certified gain for alpha = 0.05,
beta = 1.05 and an inflow that steps between 160 % and 40 % of its nominal value every 30 s, so
every plant keeps transmitting for the whole horizon (about 50 samples per plant per 600 s).

While it runs, the resident memory and CPU time of every process are sampled every
``--sample-every`` wall seconds. At the end it checks, and prints with the numbers:

- every plant was followed by exactly one observer (the shards are disjoint and complete);
- per plant: samples accepted = samples the sensor sent, none lost, the session ended;
- per plant: the observer's final estimate equals an offline run of that plant alone
  (:class:`SampleSource` + :class:`BracketObserver` in this process), to 1e-9;
- memory: no process grew by more than ``--rss-growth-mb`` MB between the end of the warm-up
  (``--warmup`` of the run's wall time) and the end.

Exits 0 if every check passed, 1 otherwise; the report is also written as JSON to
``DIR/soak.json`` (``--out``, default ``runs/soak-<time>``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from etpo.benchmarks.machine import command_line, machine_info  # noqa: E402
from etpo.design_tool.design import design_gain, make_design  # noqa: E402
from etpo.processes import Child, etpo_argv, free_port  # noqa: E402
from etpo.sensor_service.fleet import fleet_ids, fleet_x0  # noqa: E402
from etpo.shared.design_file import Design, EventLawConfig, load_design, save_design  # noqa: E402
from etpo.shared.observer import BracketObserver  # noqa: E402
from etpo.shared.plant_file import InputSchedule, load_plant_file  # noqa: E402
from etpo.shared.sensor_core import SampleSource  # noqa: E402
from etpo.shared.shutdown import StopFlag  # noqa: E402

SPREAD = 0.9
FINAL_TOL = 1e-9
#: The inflow steps every STEP seconds between HIGH and LOW times its nominal value.
STEP, HIGH, LOW = 30.0, 1.6, 0.4


def soak_design(horizon: float) -> Design:
    """The three tanks with a certified gain for alpha 0.05 and a square-wave inflow."""
    pf = load_plant_file(ROOT / "examples" / "three_tank.toml", warn=False)
    law = EventLawConfig(alpha=0.05, beta=1.05)
    design = make_design(pf, law, design_gain(pf.system, law, method="lp"))
    u0 = design.scenario.input.values[0]
    times = np.arange(0.0, horizon, STEP)
    values = np.array([u0 * (HIGH if k % 2 == 0 else LOW) for k in range(len(times))])
    scenario = design.scenario.with_overrides(horizon=horizon)
    return design.with_scenario(replace(scenario, input=InputSchedule(times, values)))


def _offline_final(args: tuple[str, int, int]) -> tuple[int, list[float], list[float], int]:
    """Final bracket and event count of plant ``k`` of ``n`` run alone (in a worker process)."""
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
    return k, [float(v) for v in est.upper], [float(v) for v in est.lower], count


class _Sampler:
    """RSS and CPU time of the children, every ``every`` wall seconds."""

    def __init__(self, children: list[Child], every: float) -> None:
        self.children = children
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=1000)
    p.add_argument("--horizon", type=float, default=600.0, help="plant seconds")
    p.add_argument("--speed", type=float, default=1.0, help="plant seconds per wall second (0: as fast as possible)")
    p.add_argument("--sensors", type=int, default=2, help="sensor processes (they split the plants)")
    p.add_argument("--observers", type=int, default=2, choices=(1, 2, 3, 4), help="1, or one per sensor")
    p.add_argument("--publish-rate", type=float, default=1.0, help="observer grid estimates per plant second")
    p.add_argument("--cache", type=int, default=200, help="publisher cache per plant")
    p.add_argument("--sample-every", type=float, default=5.0, help="wall seconds between memory samples")
    p.add_argument("--warmup", type=float, default=0.2, help="fraction of the run before memory growth is counted")
    p.add_argument("--rss-growth-mb", type=float, default=32.0, help="allowed growth per process after warm-up")
    p.add_argument("--jobs", type=int, default=2, help="worker processes for the offline references")
    p.add_argument("--out", default=None, metavar="DIR")
    args = p.parse_args(argv)
    if args.observers not in (1, args.sensors):
        p.error("--observers must be 1 or equal to --sensors")
    if args.plants < args.sensors:
        p.error("--plants must be at least --sensors")
    out = Path(args.out or f"runs/soak-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    design = soak_design(args.horizon)
    design_path = out / "design.toml"
    save_design(design, design_path)
    counts = [args.plants // args.sensors + (1 if j < args.plants % args.sensors else 0) for j in range(args.sensors)]
    bases = [f"soak{j}" for j in range(args.sensors)]
    patterns = ["etpo/soak$*/y"] if args.observers == 1 else [f"etpo/{b}-$*/y" for b in bases]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    children: list[Child] = []
    started = time.monotonic()
    report: dict[str, Any] = {
        "command": command_line(),
        "machine": machine_info(),
        "config": {k: v for k, v in vars(args).items() if k != "out"} | {"design_id": design.design_id},
    }
    ok = True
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
                              str(args.publish_rate), "--max-plants", str(args.plants),
                              "--summary", str(out / f"observer{i}.json")),
                    out / f"observer{i}.log",
                )  # fmt: skip
                children.append(o)
                observers.append(o)
            for o in observers:
                o.wait_for_line("following ", 60, stop)
            sensors = []
            for j, (base, n) in enumerate(zip(bases, counts, strict=True)):
                s = Child(
                    f"sensor{j}",
                    etpo_argv("sensor", str(design_path), *client, "--plant-id", base, "--plants", str(n),
                              "--x0-spread", str(SPREAD), "--speed", str(args.speed), "--cache", str(args.cache),
                              "--linger", "3", "--summary", str(out / f"sensor{j}.json")),
                    out / f"sensor{j}.log",
                )  # fmt: skip
                children.append(s)
                sensors.append(s)
            sampler = _Sampler(children, args.sample_every)
            run_started = time.monotonic()
            expected_wall = args.horizon / args.speed if args.speed > 0 else 0.0
            budget = expected_wall * 1.5 + 600.0
            while any(s.proc.poll() is None for s in sensors):
                sampler.poll(time.monotonic() - run_started)
                if stop.wait(0.5) or time.monotonic() - run_started > budget:
                    print("soak: interrupted or over its time budget", file=sys.stderr)
                    return 1
            sampler.poll(math.inf)  # a last sample at the end
            run_wall = time.monotonic() - run_started
            for s in sensors:
                if s.proc.returncode != 0:
                    print(f"soak: {s.name} failed: {s.tail()}", file=sys.stderr)
                    return 1
            time.sleep(2.0)  # the last estimates and the END statuses reach the observers
            for o in observers:
                o.stop()
        finally:
            for c in reversed(children):
                c.stop()
    sensor_sums = [json.loads((out / f"sensor{j}.json").read_text()) for j in range(args.sensors)]
    observer_sums = [json.loads((out / f"observer{i}.json").read_text()) for i in range(len(patterns))]
    sent = {pid: s for summ in sensor_sums for pid, s in summ["plants"].items()}
    followed: dict[str, dict] = {}
    duplicates = 0
    for summ in observer_sums:
        for pid, plant in summ["plants"].items():
            duplicates += pid in followed
            followed[pid] = plant
    ids = [pid for base, n in zip(bases, counts, strict=True) for pid in fleet_ids(base, n)]
    missing = sorted(set(ids) - set(followed))
    bad_counts = [
        pid for pid in ids if pid in followed and followed[pid]["received"] != {"accepted": sent[pid]["samples_sent"]}
    ]
    lost = sum(followed[pid]["lost"] for pid in ids if pid in followed)
    not_ended = [pid for pid in ids if pid in followed and followed[pid]["status"] != "ended"]
    t_ref = time.monotonic()
    jobs = [(str(design_path), k, n) for n in counts for k in range(n)]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        refs = list(pool.map(_offline_final, jobs, chunksize=16))
    ref_seconds = time.monotonic() - t_ref
    worst, mismatched, count_diff = 0.0, [], []
    for pid, (_, up, lo, count) in zip(ids, refs, strict=True):
        plant = followed.get(pid)
        if plant is None or plant["final"] is None:
            continue
        diff = max(
            float(np.max(np.abs(np.array(plant["final"]["upper"]) - up))),
            float(np.max(np.abs(np.array(plant["final"]["lower"]) - lo))),
        )
        worst = max(worst, diff)
        if diff > FINAL_TOL:
            mismatched.append(pid)
        if count != sent[pid]["samples_sent"]:
            count_diff.append(pid)
    memory = sampler.memory(args.warmup * run_wall)
    grew = {
        name: m["growth_after_warmup_mb"]
        for name, m in memory.items()
        if m["growth_after_warmup_mb"] > args.rss_growth_mb
    }
    total_sent = sum(s["samples_sent"] for s in sensor_sums)
    per_plant = [sent[pid]["samples_sent"] for pid in ids]
    checks = {
        "every plant followed once": not missing and not duplicates,
        "accepted == sent for every plant": not bad_counts,
        "no sample lost": lost == 0,
        "every session ended": not not_ended,
        "sent == offline count for every plant": not count_diff,
        f"final == offline to {FINAL_TOL:g}": not mismatched,
        f"rss growth <= {args.rss_growth_mb:g} MB after warm-up": not grew,
        "no internal error": all(s.get("internal_errors", 0) == 0 for s in observer_sums),
    }
    ok = all(checks.values())
    report |= {
        "run_wall_s": round(run_wall, 1),
        "total_wall_s": round(time.monotonic() - started, 1),
        "samples_sent": total_sent,
        "samples_per_plant": {
            "min": min(per_plant),
            "mean": round(sum(per_plant) / len(per_plant), 1),
            "max": max(per_plant),
        },
        "payload_bytes": sum(s["payload_bytes"] for s in sensor_sums),
        "periodic_equivalent_1s": sum(s["periodic_equivalent"] for s in sensor_sums),
        "sensor_max_lag_s": max(s["max_lag_s"] for s in sensor_sums),
        "estimates_published": sum(p["estimates_published"] for p in followed.values()),
        "lost": lost,
        "worst_final_diff": worst,
        "offline_reference_s": round(ref_seconds, 1),
        "memory": memory,
        "memory_samples": sampler.rows,
        "checks": checks,
        "problems": {"missing": missing[:20], "duplicates": duplicates, "bad_counts": bad_counts[:20],
                     "not_ended": not_ended[:20], "mismatched": mismatched[:20], "count_diff": count_diff[:20],
                     "rss_grew": grew},
    }  # fmt: skip
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    _print(report)
    return 0 if ok else 1


def _print(r: dict[str, Any]) -> None:
    c = r["config"]
    print(
        f"soak: {c['plants']} plants x {c['horizon']:g} s plant time at speed {c['speed']:g}, {c['sensors']} sensor "
        f"and {c['observers']} observer process(es), one router; run {r['run_wall_s']} s wall"
    )
    spp = r["samples_per_plant"]
    print(
        f"  samples sent     {r['samples_sent']} ({spp['min']}-{spp['max']} per plant, mean {spp['mean']}); "
        f"periodic 1 s baseline {r['periodic_equivalent_1s']}; {r['payload_bytes']} payload bytes"
    )
    print(f"  estimates        {r['estimates_published']} published; sensor max lag {r['sensor_max_lag_s']:.3f} s")
    print(f"  lost             {r['lost']}; worst |final - offline| {r['worst_final_diff']:.1e}")
    for name, m in r["memory"].items():
        print(
            f"  {name:<15s}  rss {m['rss_start_mb']:.1f} -> {m['rss_after_warmup_mb']:.1f} (warm) -> "
            f"{m['rss_end_mb']:.1f} MB (max {m['rss_max_mb']:.1f}, growth {m['growth_after_warmup_mb']:+.1f}), "
            f"cpu {m['cpu_s']:.1f} s"
        )
    for name, passed in r["checks"].items():
        print(f"  [{'ok' if passed else 'FAIL'}] {name}")


if __name__ == "__main__":
    sys.exit(main())
