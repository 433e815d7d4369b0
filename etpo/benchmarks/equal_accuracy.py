"""``etpo bench accuracy``: transmissions (and bytes) each law needs for a given *guaranteed* accuracy.

Scenarios (:func:`make_scenarios`):

- Example 1 (the paper's academic plant, etpo's certified gain at alpha 0.3), both states' bracket
  half-widths after ``T/2``;
- the three tanks as the robust interval model of ``examples/three_tank_interval.toml`` (issue 15's
  path) with a declared disturbance bound ``|w| <= 2e-5 m/s``, inflow steps (+15 % at 100 s,
  -10 % at 250 s) and the *nonlinear* plant simulated; the measured tank's bracket after ``T/2``
  (the unmeasured tanks' half-widths are fixed by the interval model whatever is sent: reported);
- the cascaded-tanks record (``etpo fit`` then ``etpo design``, as ``tests/conftest.py``'s ``tanks``),
  replayed: the time-averaged half-width of the output bracket after ``T/2`` (the record saturates
  at 10 V; a saturated reading proves only ``y >= 10``, so no law has a small *worst* width there);
- not in ``--quick``: the same record with the pump's input as a program the observer knows
  (``etpo fit --input-program --input-band 0``, :mod:`etpo.shared.input_band`): the sensor sends the
  output alone, which is what event-based estimation assumes when the estimator sits with the controller.

Accuracy levels are fixed per scenario in its own unit, from loose to a little above the tightest
any law can reach there (Example 1: x2's half-width after ``T/2`` is 0.0084 whatever is sent; the
record: 1.47 V with every reading sent periodically, the noise bound being 0.54 V); ``--quick``
runs the second level only (:data:`QUICK_LEVEL`; on the record, the declared band and the whole
range only). At each level every law is searched with :func:`etpo.design_tool.tune.tune` (one run
cache per scenario) for the fewest transmissions meeting it; the zero-order-hold Luenberger estimate
fed periodic samples (:func:`etpo.benchmarks.accuracy.zoh_luenberger`) is searched the same way on its *error* against
the truth (the record: against the readings) -- a point estimate, not a guarantee, and labelled so.

On the record every law, the baselines alike, is also searched over the held input's band
(:func:`etpo.design_tool.tune.default_bands`: the declared 1 V times 1, 2, 4, 8 and the input's whole
range), each band with the disturbance bound re-declared for it (:mod:`etpo.shared.input_band`); the
ZOH reference keeps the declared band.

Wire bytes: :mod:`etpo.benchmarks.equal_accuracy_wire` runs the best designs through the packet
benchmark's lab.
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from etpo.benchmarks.accuracy import zoh_luenberger
from etpo.design_tool.accuracy_spec import AccuracySpec
from etpo.design_tool.tune import (
    FAMILIES,
    Point,
    Recorded,
    Simulated,
    best_point,
    cache_key,
    default_bands,
    law_design,
    search_scalar,
    tune,
)
from etpo.shared.design_file import Design
from etpo.shared.input_band import program_of
from etpo.shared.plant_file import InputSchedule

__all__ = [
    "BASELINES",
    "ETPO_LAWS",
    "QUICK_LEVEL",
    "ZOH",
    "AccuracyScenario",
    "make_scenarios",
    "run_equal_accuracy",
    "run_scenario",
]

#: The level ``--quick`` runs (an index into each scenario's levels).
QUICK_LEVEL = 1
#: etpo's event laws; the baselines are send-on-delta (``absolute``, its bracket now guaranteed too) and
#: ``periodic`` (guaranteed bracket); :data:`ZOH` is a reference (an error, not a guarantee), not a target.
ETPO_LAWS = ("relative", "mixed", "predictive")
BASELINES = ("absolute", "periodic")
ZOH = "zoh-luenberger"
#: A baseline needing more than this many transmissions must be beaten, not only tied.
HANDFUL = 5
#: A simulated run stops past this many transmissions (twice what the shortest period tried sends).
MAX_EVENTS = 4000
#: Search effort (coarse grid points, bisection steps): full and ``--quick``.
EFFORT = {False: (12, 6), True: (8, 3)}

Progress = Callable[[str], None]


@dataclass(frozen=True, eq=False)
class AccuracyScenario:
    """One scenario of the benchmark.

    Attributes
    ----------
    name, title : str
    design : Design
        Plant, gain, initial bracket and scenario; the searched laws replace its law.
    runner : Simulated or Recorded
    spec : AccuracySpec
        The requirements (their bounds are replaced by each level).
    example : str or None
        The packet lab's example name when the lab can run it (``academic``, ``three_tank``).
    unit : str
        Unit of the accuracy (for tables).
    levels : tuple of float
        The accuracy levels (the bound of every requirement), loosest first.
    note : str
        What the spec leaves out and why.
    """

    name: str
    title: str
    design: Design
    runner: Simulated | Recorded
    spec: AccuracySpec
    example: str | None
    unit: str
    levels: tuple[float, ...]
    note: str = ""


def _example1() -> AccuracyScenario:
    from etpo.benchmarks.cases import make_case

    d = make_case("academic", 0.3).design
    spec = AccuracySpec.parse("x1<=1,x2<=1@T/2", n=2, r=1)
    return AccuracyScenario(
        "example1",
        "Example 1 (alpha 0.3 gain)",
        d,
        Simulated(max_events=MAX_EVENTS, label="Example 1"),
        spec,
        "academic",
        "",
        (0.1, 0.05, 0.02, 0.01),
        "x2 is unmeasured; after T/2 its half-width is set by the dynamics",
    )


def _three_tanks() -> AccuracyScenario:
    from etpo.design_tool.robust_example import robust_three_tanks

    d = robust_three_tanks()
    spec = AccuracySpec.parse("y1<=1@T/2", n=3, r=1)
    note = "H1 and H3 are unmeasured: their half-widths after T/2 are set by the interval model, not by the law"
    return AccuracyScenario(
        "three_tanks",
        "three tanks (nonlinear, inflow steps, |w| <= 2e-5 m/s)",
        d,
        Simulated(plant="nonlinear", max_events=MAX_EVENTS, label="three tanks"),
        spec,
        "three_tank",
        "m",
        (0.02, 0.01, 0.005, 0.002),
        note,
    )


def _record(workdir: Path, *, program: bool = False) -> AccuracyScenario:
    """The record as the sensor carries its input (held within a band), or with ``program`` as a known
    input program (``etpo fit --input-program --input-band 0``: the observer knows the pump's input)."""
    from etpo.cli import main as etpo_main
    from etpo.resources import example_record
    from etpo.shared.design_file import load_design

    record = example_record("cascaded_tanks") / "estimation.csv"
    stem = "tanks-program" if program else "tanks"
    plant, design = workdir / f"{stem}.toml", workdir / f"{stem}-design.toml"
    fit_flags = ["--input-band", "0", "--input-program"] if program else ["--input-band", "1.0"]
    with contextlib.redirect_stdout(sys.stderr):  # their reports are progress here; stdout is the bench's
        for argv in (
            ["fit", str(record), "-o", str(plant), *fit_flags],
            ["design", str(plant), "--alpha", "0.1", "--beta", "1.1", "-o", str(design)],
        ):
            if etpo_main(argv) != 0:
                raise RuntimeError(f"etpo {' '.join(argv)} failed")
    d = load_design(design)
    label = "cascaded-tanks record, input program known" if program else "cascaded-tanks record"
    runner = replace(Recorded.from_files(record, d, plant), label=label)
    spec = AccuracySpec.parse("mean:y1<=1@T/2", n=d.system.n, r=d.system.r)
    note = "time-averaged output half-width: saturated readings (y = 10 V) prove only y >= 10"
    if program:
        note += (
            "; the pump's input is the record's, known to the observer as a program (input_reference = program, "
            "band 0): the sensor never sends it"
        )
    return AccuracyScenario(
        "record_program" if program else "record",
        "cascaded-tanks record, input program known to the observer (etpo fit --input-program)"
        if program
        else "cascaded-tanks record (etpo fit + etpo design)",
        d,
        runner,
        spec,
        None,
        "V",
        (8.0, 4.0, 2.0, 1.6),
        note,
    )


def make_scenarios(workdir: Path, *, quick: bool = False) -> list[AccuracyScenario]:
    """Example 1, the three tanks and the cascaded-tanks record (its fit and design written to ``workdir``),
    and, unless ``quick``, the record with its input as a known program."""
    return [_example1(), _three_tanks(), _record(workdir), *([] if quick else [_record(workdir, program=True)])]


def _point_from(
    kind: str, value: float, sends: int, achieved: tuple[float, ...], spec: AccuracySpec, design_id: str
) -> Point:
    return Point(
        kind,
        "period",
        value,
        sends,
        achieved,
        True,
        0,
        spec.met(achieved),
        design_id,
        "point estimate error, not a guarantee",
    )


def _zoh_outcome(scn: AccuracyScenario, period: float, spec: AccuracySpec, cache: dict[Any, Any]) -> Point:
    """The ZOH Luenberger estimate fed the periodic law's samples at ``period``: its error statistic."""
    d = law_design(scn.design, "periodic", period)
    key = ("zoh", d.design_id)
    if key not in cache:
        if isinstance(scn.runner, Recorded):
            rep = scn.runner.replay(d)
            held = InputSchedule(np.array([ev.t for ev in rep.events]), np.array([ev.u for ev in rep.events]))
            sc = scn.design.scenario
            dz = (  # the input it knows: the sampled one held, or the program
                scn.design
                if program_of(scn.design) is not None
                else scn.design.with_scenario(type(sc)(sc.x0, sc.xhat0, sc.xlow0, sc.horizon, held))
            )
            z = zoh_luenberger(dz, rep.events, rep.t)
            cache[key] = (len(rep.events), rep.t, z, None, rep.y)
        else:
            from etpo.design_tool.simulation import simulate

            sim = simulate(d, plant=scn.runner.plant)
            cache[key] = (len(sim.events), sim.t, zoh_luenberger(scn.design, sim.events, sim.t), sim.x, None)
    sends, t, z, x, y = cache[key]
    horizon = float(t[-1] - t[0])
    errs = spec.errors(t - t[0], z, scn.design.system.C, horizon, state=x, output=y)
    return _point_from(ZOH, period, sends, errs, spec, d.design_id)


def _row_law(p: Point | None, verified: bool, outcome_n: int | None) -> dict[str, Any] | None:
    if p is None:
        return None
    row = {
        "sends": p.sends,
        "param": p.param,
        "value": p.value,
        "achieved": list(p.achieved),
        "violations": p.violations,
        "verified": verified,
        "design_id": p.design_id,
    }
    if p.input_band is not None:
        row["input_band"] = p.input_band
    if outcome_n:
        row["output_coverage"] = 1.0 - p.violations / outcome_n
    return row


def _targets(row: dict[str, Any], record: bool) -> list[dict[str, Any]]:
    """The issue's targets for one level: what was compared, the ratio, and whether it passed."""
    laws = row["laws"]
    best = row["best_etpo"]
    out: list[dict[str, Any]] = []
    if best is None:
        met = [k for k in BASELINES if laws.get(k) is not None]
        ok = not met
        detail = f"no etpo law met it; {', '.join(met)} did" if met else "no law met it"
        out.append({"target": "an etpo law meets the level", "ok": ok, "detail": detail})
        return out
    b = laws[best]["sends"]
    for base in BASELINES:
        cell = laws.get(base)
        if cell is None:
            out.append(
                {
                    "target": f"best etpo law <= {base}",
                    "ok": True,
                    "ratio": None,
                    "detail": f"{base} never met the level",
                }
            )
            continue
        s = cell["sends"]
        must_beat = s > HANDFUL
        ok = b < s if must_beat else b <= s
        out.append(
            {
                "target": f"best etpo law {'<' if must_beat else '<='} {base}",
                "ok": ok,
                "ratio": s / b,
                "detail": f"{best} {b} vs {base} {s}",
            }
        )
    if record:
        for base, need in (("absolute", 2.0), ("periodic", 10.0)):
            cell = laws.get(base)
            ratio = None if cell is None else cell["sends"] / b
            if cell is not None and cell["sends"] <= HANDFUL:
                # ok None: not applicable. Fewer than a handful by a factor is no saving anyone measures (at
                # 8 V every law meets the level with its first sample): listed as such, not counted.
                detail = f"{best} {b} vs {base} {cell['sends']}: {base} needs a handful, no ratio is asked"
                out.append({"target": f">= {need:g}x fewer than {base}", "ok": None, "ratio": ratio, "detail": detail})
                continue
            ok = cell is None or ratio >= need
            detail = (
                f"{base} never met the level"
                if cell is None
                else f"{best} {b} vs {base} {cell['sends']}: {ratio:.2f}x"
                + ("" if ok else f", short of {need:g}x by a factor {need / ratio:.2f}")
            )
            out.append({"target": f">= {need:g}x fewer than {base}", "ok": ok, "ratio": ratio, "detail": detail})
    return out


def run_scenario(scn: AccuracyScenario, *, quick: bool, progress: Progress) -> dict[str, Any]:
    """Every law and the ZOH reference at every level of ``scn`` (see the module docstring)."""
    coarse, refine = EFFORT[quick]
    cache: dict[Any, Any] = {}
    levels = scn.levels[QUICK_LEVEL : QUICK_LEVEL + 1] if quick else scn.levels
    progress(f"{scn.title}: levels {', '.join(f'{v:g}' for v in levels)} {scn.unit}")
    n_readings = len(scn.runner.readings) if isinstance(scn.runner, Recorded) else None
    lo, hi = FAMILIES["periodic"].range(scn.design, scn.runner)
    cap = int(2 * scn.runner.horizon(scn.design) / lo)  # twice what the shortest period sends: beyond, stop
    rows = []
    bands = default_bands(scn.design, scn.runner)  # the record: every law searched over the same input bands
    if bands is not None and quick:
        bands = tuple(sorted({bands[0], bands[-1]}))  # the smoke test: the declared band and the whole range
    if bands is not None:
        progress(f"  input bands searched with every law: {', '.join(f'{b:.4g}' for b in bands)}")
    for level in levels:
        spec = scn.spec.with_bound(level)
        progress(f"  level {level:.4g} {scn.unit} ({spec.text})")
        res = tune(
            scn.design, spec, scn.runner, list(FAMILIES), None, coarse=coarse, refine=refine, cache=cache,
            max_sends=cap, bands=bands,
        )  # fmt: skip
        zoh_pts = search_scalar(lambda v, s=spec: _zoh_outcome(scn, v, s, cache), lo, hi, coarse, refine, spec, cap)
        zoh_best = best_point(zoh_pts, spec)
        laws = {k: _row_law(lr.best, lr.verified, n_readings) for k, lr in res.laws.items()}
        laws[ZOH] = _row_law(zoh_best, True, None)
        if laws[ZOH] is not None:
            laws[ZOH]["note"] = "point-estimate error of the ZOH Luenberger observer, not a guarantee"
        band = [(laws[k]["sends"], k) for k in ETPO_LAWS if laws.get(k) is not None]
        every = [p for lr in res.laws.values() for p in lr.points]
        row = {
            "level": level,
            "spec": spec.text,
            "laws": laws,
            "best_etpo": min(band)[1] if band else None,
            "violations": sum(p.violations for p in every if p.valid),
            "evaluated": len(every) + len(zoh_pts),
            "unmeasured": _unmeasured(scn, res.laws, cache),
        }
        row["targets"] = _targets(row, isinstance(scn.runner, Recorded))
        cells = ", ".join(f"{k} {v['sends']}" if v else f"{k} -" for k, v in laws.items())
        progress(f"    {cells}")
        rows.append(row)
    return {
        "scenario": scn.name,
        "title": scn.title,
        "design_id": scn.design.design_id,
        "spec": scn.spec.template(),
        **({"input_bands": list(bands)} if bands is not None else {}),
        "unit": scn.unit,
        "note": scn.note,
        "rows": rows,
    }


def _unmeasured(scn: AccuracyScenario, laws: dict[str, Any], cache: dict[Any, Any]) -> dict[str, list[float]] | None:
    """For the tanks: the half-width range after ``T/2`` of each unmeasured state over every law's best point."""
    if scn.name != "three_tanks":
        return None
    vals: dict[str, list[float]] = {}
    for lr in laws.values():
        if lr.best is None:
            continue
        d = law_design(scn.design, lr.kind, lr.best.value, input_band=lr.best.input_band)
        key = cache_key(d, scn.runner)  # the search's own run of this point
        o = cache[key] if key in cache else scn.runner.run(d)
        half = 0.5 * (o.upper - o.lower)[o.t >= 0.5 * scn.runner.horizon(d)]
        for i, name in ((0, "H1"), (2, "H3")):
            vals.setdefault(name, []).append(float(np.max(half[:, i])))
    return {k: [min(v), max(v)] for k, v in vals.items()}


def run_equal_accuracy(
    *, quick: bool, progress: Progress, wire: str | None = "auto", workdir: Path | None = None
) -> dict[str, Any]:
    """The whole benchmark (``wire=None``: no lab, offline only). ``ok``: zero bracket violations and full coverage."""
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="etpo-accuracy-")
        workdir = Path(tmp.name)
    try:
        progress("building the scenarios (the record: etpo fit + etpo design)")
        scenarios = make_scenarios(workdir, quick=quick)
        results = [run_scenario(s, quick=quick, progress=progress) for s in scenarios]
        wire_report = {}
        if wire:
            from etpo.benchmarks.equal_accuracy_wire import measure_wire

            wire_report = measure_wire(scenarios, results, wire=wire, progress=progress)
    finally:
        if tmp is not None:
            tmp.cleanup()
    violations = sum(r["violations"] for res in results for r in res["rows"])
    coverage_ok = all(
        cell.get("output_coverage", 1.0) == 1.0
        for res in results
        for r in res["rows"]
        for cell in r["laws"].values()
        if cell is not None
    )
    targets = [t for res in results for r in res["rows"] for t in r["targets"]]
    return {
        "scenarios": results,
        "wire": wire_report,
        "violations": violations,
        "coverage_ok": coverage_ok,
        "targets_met": sum(t["ok"] is True for t in targets),
        "targets": sum(t["ok"] is not None for t in targets),
        "targets_not_applicable": sum(t["ok"] is None for t in targets),
        "ok": violations == 0 and coverage_ok,
    }
