"""``etpo tune``'s search: for each event law, the parameter with the fewest transmissions that meets an accuracy.

Each law has one searched parameter (:data:`FAMILIES`); a larger value means a wider band (or a
longer period), so fewer transmissions and a wider bracket. The count is monotone in the
parameter only roughly (an event moved in time changes the ones after it), so the search is:

1. a coarse log grid over the law's range, evaluated from the cheapest end (largest value) down,
   stopping :data:`EXTRA_BELOW` points after the first value that meets the SPEC, or when
   :data:`PLATEAU` points in a row bought no accuracy;
2. a log-bisection between that value and its cheaper, failing neighbour;
3. the answer is the *evaluated* point meeting the SPEC with the fewest transmissions (ties: the
   better accuracy), run once more to check that it reproduces (``verified``).

With ``bands`` (``etpo tune --replay``: the declared input band times :data:`~etpo.shared.input_band.BAND_FACTORS`
and the input's whole range) the search runs once per held-input band, on the design with its
disturbance bound re-declared for that band (:func:`~etpo.shared.input_band.with_input_band`), and
the answer is the best point over every band: the band is searched jointly with the law's
parameter, for every law alike (the baselines too).

A point meets the SPEC only when its run is guaranteed (the declared assumptions hold, the bracket
held on the simulation's grid or covered every reading of a record) and every requirement's
guaranteed half-width is within its bound (:class:`~etpo.design_tool.accuracy_spec.AccuracySpec`).
A run is a simulation (:class:`Simulated`, :func:`~etpo.design_tool.simulation.simulate`) or the
replay of a measured record (:class:`Recorded`, :func:`~etpo.design_tool.replay.replay`).

Pure: no printing, no files (``progress`` is the caller's callback).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from etpo.design_tool.accuracy_spec import AccuracySpec
from etpo.shared.design_file import Design
from etpo.shared.errors import InputError
from etpo.shared.input_band import band_grid, input_range, reband, with_input_band
from etpo.shared.laws import KINDS
from etpo.shared.observer import bracket_tolerance
from etpo.shared.readings import Reading
from etpo.shared.readings_cli import RecordSetup
from etpo.shared.sensor_core import ZenoError
from etpo.shared.uncertainty import Uncertainty

if TYPE_CHECKING:
    from etpo.design_tool.replay import ReplayResult

__all__ = [
    "COARSE",
    "EXTRA_BELOW",
    "FAMILIES",
    "PLATEAU",
    "REFINE",
    "LawFamily",
    "LawResult",
    "Outcome",
    "Point",
    "Recorded",
    "Scenario",
    "Simulated",
    "TuneResult",
    "best_point",
    "cache_key",
    "default_bands",
    "describe",
    "law_design",
    "search_counts",
    "search_scalar",
    "tune",
]

#: Points of the coarse log grid, bisection steps, and grid points tried past the first that meets.
COARSE = 12
REFINE = 6
EXTRA_BELOW = 1
PLATEAU = 3
#: The ``mixed`` law's fixed relative half-width while its ``delta`` is searched.
MIXED_REL = 0.05

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Outcome:
    """One run of a law on a scenario: what was sent and the bracket it left.

    Attributes
    ----------
    sends : int
        Transmissions, the first one included.
    t, upper, lower : ndarray
        The bracket at the run's times (a simulation's dense grid, or every reading of a record).
    valid : bool
        The run is guaranteed and the bracket held (simulation) or covered every reading (record).
    violations : int
        Grid points where the true state left the bracket, or readings outside the output bracket.
    note : str
        Why the run is not valid (empty when it is).
    """

    sends: int
    t: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    valid: bool
    violations: int
    note: str = ""


class Scenario(Protocol):
    """Where a law is evaluated: a simulated scenario or a measured record."""

    label: str

    def run(self, design: Design) -> Outcome:
        """Run ``design`` (its law) and return what it sent and the bracket."""
        ...

    def horizon(self, design: Design) -> float:
        """The span of plant time a run covers (seconds)."""
        ...

    def output_scale(self, design: Design) -> float:
        """A typical output magnitude (``max |y|``): the scale of a band's ``delta``."""
        ...

    def min_period(self, design: Design) -> float:
        """The shortest period worth trying for the periodic law."""
        ...


@dataclass(frozen=True)
class Simulated:
    """The design's own scenario, simulated (:func:`~etpo.design_tool.simulation.simulate` options).

    A run with more than ``max_events`` transmissions counts as not meeting any SPEC.
    """

    plant: str = "linear"
    monitor: str = "exact"
    h: float = 1e-3
    max_events: int = 20_000
    label: str = "simulated scenario"

    def run(self, design: Design) -> Outcome:
        from etpo.design_tool.simulation import simulate

        try:
            r = simulate(design, plant=self.plant, monitor=self.monitor, h=self.h, max_events=self.max_events)
        except ZenoError:
            return _overflow(self.max_events)
        m = r.metrics
        tol = float(bracket_tolerance(np.stack([r.x, r.upper])))
        bad = int(np.count_nonzero(np.any((r.x > r.upper + tol) | (r.x < r.lower - tol), axis=1)))
        notes = [*m.guarantee_notes, *(f"assumption failed: {f.name}" for f in m.failed_assumptions)]
        if not m.bracket_held:
            notes.append("the bracket broke")
        valid = m.guaranteed and m.bracket_held
        return Outcome(m.transmissions, r.t, r.upper, r.lower, valid, bad, "; ".join(notes))

    def horizon(self, design: Design) -> float:
        return float(design.scenario.horizon)

    def output_scale(self, design: Design) -> float:
        from etpo.shared.sensor_core import SampleSource

        _, _, Y = SampleSource(design, plant=self.plant).trajectory(design.scenario.horizon / 500)
        return float(np.max(np.abs(Y))) or 1.0

    def min_period(self, design: Design) -> float:
        return float(design.scenario.horizon) / 2000


@dataclass(frozen=True)
class Recorded:
    """A measured record, replayed (:func:`~etpo.design_tool.replay.replay` options)."""

    readings: tuple[Reading, ...]
    period: float
    uncertainty: Uncertainty | None = None
    input_band: float = 0.0
    covered_band: float | None = None
    label: str = "record"

    @classmethod
    def from_files(cls, record: str | Path, design: Design, plant_file: str | Path | None = None) -> Recorded:
        """The record at ``record`` with the column mapping and bounds of ``plant_file``'s ``[record]``
        table (what ``etpo tune --replay RECORD --plant-file PLANT`` reads).

        Raises
        ------
        InputError
            A bad record, plant file or column, bounds other than the design's, or under two readings.
        """
        from etpo.shared.readings_cli import record_setup

        flags = argparse.Namespace(
            plant_file=None if plant_file is None else str(plant_file), time_column=None, output_columns=None,
            input_columns=None, input_band=None,
        )  # fmt: skip
        return cls.from_setup(record_setup(str(record), flags, design), f"record {record}")

    @classmethod
    def from_setup(cls, setup: RecordSetup, label: str) -> Recorded:
        """A loaded record (:func:`etpo.shared.readings_cli.record_setup`: readings, bounds, input band)."""
        from etpo.shared.readings import record_readings

        readings = tuple(record_readings(setup.record))
        if len(readings) < 2:
            raise InputError(f"{label}: at least two readings are needed")
        unc = setup.plant_file.uncertainty if setup.plant_file is not None else None
        return cls(readings, setup.record.period, unc, setup.input_band, setup.covered_band, label=label)

    def replay(self, design: Design) -> ReplayResult:
        """:func:`~etpo.design_tool.replay.replay` of the record under ``design``'s law; the sensor holds
        the input within the band the design's bounds cover when it declares one (its id), else within
        :attr:`input_band`."""
        from etpo.design_tool.replay import replay

        held = None if design.uncertainty is None else design.uncertainty.input_band
        band = self.input_band if held is None else held
        return replay(
            design, list(self.readings), period=self.period, uncertainty=self._judge(design),
            input_band=band, covered_band=self.covered_band,
        )  # fmt: skip

    def _judge(self, design: Design) -> Uncertainty | None:
        """The bounds the coverage is judged with: the plant file's, re-declared for the design's input band
        (only the noise bound and the sensor's range enter the coverage; the band moves ``w`` alone)."""
        held = None if design.uncertainty is None else design.uncertainty.input_band
        if self.uncertainty is None or held is None or self.uncertainty.input_band == held:
            return self.uncertainty
        return reband(self.uncertainty, held)

    def input_range(self) -> float:
        """The input's whole range over the record (a band at least this sends the input once)."""
        return input_range(rd.u for rd in self.readings)

    def run(self, design: Design) -> Outcome:
        r = self.replay(design)
        bad = int(np.count_nonzero(~r.covered))
        notes = [*r.notes, *(f"assumption failed: {f['name']}" for f in r.failed_assumptions())]
        valid = r.guaranteed and r.output_coverage == 1.0
        return Outcome(len(r.events), r.t, r.upper, r.lower, valid, bad, "; ".join(notes) if not valid else "")

    def horizon(self, design: Design) -> float:
        return float(self.readings[-1].t - self.readings[0].t)

    def output_scale(self, design: Design) -> float:
        return float(max(np.max(np.abs(rd.y)) for rd in self.readings)) or 1.0

    def min_period(self, design: Design) -> float:
        return float(self.period)


def _overflow(max_events: int) -> Outcome:
    empty = np.empty((0, 0))
    return Outcome(max_events + 1, np.empty(0), empty, empty, False, 0, f"more than {max_events} transmissions")


@dataclass(frozen=True)
class LawFamily:
    """One law with its searched parameter (larger: fewer transmissions).

    Attributes
    ----------
    kind : str
        The law (:data:`etpo.shared.laws.KINDS`).
    param : str
        The searched parameter's name in reports (``alpha``, ``delta``, ``period``).
    scale : {"alpha", "output", "period"}
        What the search range is relative to: fixed ``[1e-3, 10]``, the output's magnitude, or
        the scenario's time span (periods up to twice the horizon: one sample).
    """

    kind: str
    param: str
    scale: str

    def range(self, design: Design, scenario: Scenario) -> tuple[float, float]:
        """``(lo, hi)`` of the coarse grid."""
        if self.scale == "alpha":
            return 1e-3, 10.0
        if self.scale == "output":
            ys = scenario.output_scale(design)
            return 1e-4 * ys, 2.0 * ys
        # Up to twice the horizon: the best periodic sensor may need only t0 (or t0 and T).
        return scenario.min_period(design), 2.0 * scenario.horizon(design)


#: The laws ``etpo tune`` searches, in report order.
FAMILIES: dict[str, LawFamily] = {
    "relative": LawFamily("relative", "alpha", "alpha"),
    "absolute": LawFamily("absolute", "delta", "output"),
    "mixed": LawFamily("mixed", "delta", "output"),
    "predictive": LawFamily("predictive", "delta", "output"),
    "periodic": LawFamily("periodic", "period", "period"),
}


def law_design(
    design: Design, kind: str, value: float, *, mixed_rel: float = MIXED_REL, input_band: float | None = None
) -> Design:
    """``design`` with law ``kind`` at parameter ``value`` (the other laws' parameters at their defaults),
    its bounds re-declared for ``input_band`` when given (:func:`~etpo.shared.input_band.with_input_band`).

    ``relative``: ``alpha = value, beta = 1 + value`` (the design's ``delta`` kept as its guard);
    ``absolute``, ``predictive`` (absolute width; the declared predictor model when the design has one):
    ``delta = value``; ``mixed``: ``delta = value``
    with ``rel = mixed_rel``; ``periodic``: ``period = value``. The gain ``L`` is the design's.
    """
    if input_band is not None:
        design = with_input_band(design, input_band)
    base: dict[str, Any] = {"kind": kind, "rule": "positive", "rel": 0.0, "width": "absolute", "period": 0.0}
    v = float(value)
    if kind == "relative":
        guard = design.law.abs_threshold if design.law.kind == "relative" else 0.0
        return design.with_law(**base, alpha=v, beta=1.0 + v, abs_threshold=guard)
    if kind == "predictive":
        # A design that declares its own predictor model (``etpo fit`` writes the tangent) predicts with it.
        predictor = "declared" if design.predictor is not None else "nominal"
        return design.with_law(**base, abs_threshold=v, predictor=predictor)
    if kind == "absolute":
        return design.with_law(**base, abs_threshold=v)
    if kind == "mixed":
        return design.with_law(**{**base, "rel": float(mixed_rel)}, abs_threshold=v)
    if kind == "periodic":
        return design.with_law(**{**base, "period": v}, abs_threshold=0.0)
    raise InputError(f"unknown law {kind!r}: expected one of {', '.join(KINDS)}")


@dataclass(frozen=True)
class Point:
    """One evaluated parameter of one law."""

    kind: str
    param: str
    value: float
    sends: int
    achieved: tuple[float, ...]
    valid: bool
    violations: int
    meets: bool
    design_id: str
    note: str = ""
    #: The held input's band the point's design covers (``None``: the design declares none).
    input_band: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "law": self.kind,
            "param": self.param,
            "value": self.value,
            **({"input_band": self.input_band} if self.input_band is not None else {}),
            "sends": self.sends,
            "achieved": list(self.achieved),
            "valid": self.valid,
            "violations": self.violations,
            "meets": self.meets,
            "design_id": self.design_id,
            **({"note": self.note} if self.note else {}),
        }


@dataclass
class LawResult:
    """The search of one law: every point it evaluated, the best one, and whether it reproduced."""

    kind: str
    param: str
    points: list[Point] = field(default_factory=list)
    best: Point | None = None
    verified: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "law": self.kind,
            "param": self.param,
            "best": None if self.best is None else self.best.to_dict(),
            "verified": self.verified,
            "evaluated": [p.to_dict() for p in sorted(self.points, key=lambda p: p.value)],
        }


@dataclass
class TuneResult:
    """What :func:`tune` found: per law, and the ranking of the laws that met the SPEC."""

    spec: AccuracySpec
    scenario: str
    laws: dict[str, LawResult]
    ranking: list[Point]
    tuned: Design | None

    @property
    def winner(self) -> Point | None:
        return self.ranking[0] if self.ranking else None

    @property
    def runner_up(self) -> Point | None:
        return self.ranking[1] if len(self.ranking) > 1 else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "spec": self.spec.text,
            "scenario": self.scenario,
            "winner": None if self.winner is None else self.winner.to_dict(),
            "runner_up": None if self.runner_up is None else self.runner_up.to_dict(),
            "tuned_design_id": None if self.tuned is None else self.tuned.design_id,
            "laws": {k: v.to_dict() for k, v in self.laws.items()},
        }


def cache_key(design: Design, scenario: Scenario) -> tuple[str, int]:
    """The key of one run in :func:`tune`'s ``cache``: the law's design id on one scenario object."""
    return design.design_id, id(scenario)


class _Evaluator:
    """Runs points and remembers them (a point's outcome does not depend on the SPEC's bounds)."""

    def __init__(self, design: Design, scenario: Scenario, mixed_rel: float, cache: dict[Any, Outcome]) -> None:
        self.design, self.scenario, self.mixed_rel, self.cache = design, scenario, mixed_rel, cache

    def outcome(self, kind: str, value: float, *, fresh: bool = False) -> tuple[Design, Outcome]:
        d = law_design(self.design, kind, value, mixed_rel=self.mixed_rel)
        key = cache_key(d, self.scenario)
        if fresh or key not in self.cache:
            self.cache[key] = self.scenario.run(d)
        return d, self.cache[key]

    def point(self, fam: LawFamily, value: float, spec: AccuracySpec, *, fresh: bool = False) -> Point:
        d, o = self.outcome(fam.kind, value, fresh=fresh)
        if o.t.size:
            horizon = self.scenario.horizon(d)
            achieved = spec.achieved(o.t - o.t[0], o.upper, o.lower, d.system.C, horizon)
        else:
            achieved = tuple(np.inf for _ in spec.requirements)
        meets = o.valid and spec.met(achieved)
        band = None if d.uncertainty is None else d.uncertainty.input_band
        return Point(fam.kind, fam.param, float(value), o.sends, achieved, o.valid, o.violations, meets,
                     d.design_id, o.note, band)  # fmt: skip


def _key(p: Point, spec: AccuracySpec) -> tuple[int, float]:
    return p.sends, spec.worst_ratio(p.achieved)


def search_scalar(
    visit: Callable[[float], Point],
    lo: float,
    hi: float,
    coarse: int,
    refine: int,
    spec: AccuracySpec,
    max_sends: int | None = None,
) -> list[Point]:
    """Every point the search of the module docstring evaluates over ``[lo, hi]`` (steps 1 and 2).

    ``visit(value)`` runs one value; a larger value is cheaper. The descent also stops when
    :data:`PLATEAU` points in a row, each sending more than the initial sample, improved the worst
    requirement by less than 2 % in all (more transmissions no longer buy accuracy: the bound is
    set by something else), or past a point
    with more than ``max_sends`` transmissions. The caller picks the best point.
    """
    grid = np.geomspace(hi, lo, coarse)
    points: list[Point] = []
    first = None
    for k, v in enumerate(grid):
        points.append(visit(float(v)))
        if points[-1].meets and first is None:
            first = k
        if first is not None and k >= first + EXTRA_BELOW:
            break
        if max_sends is not None and points[-1].sends > max_sends:
            break
        if first is None and k >= PLATEAU and _stalled(points[-PLATEAU - 1 :], spec):
            break
    if first is not None and first > 0:  # bisect (log) between the first that meets and its failing neighbour
        good, bad = float(grid[first]), float(grid[first - 1])
        for _ in range(refine):
            mid = float(np.sqrt(good * bad))
            points.append(visit(mid))
            if points[-1].meets:
                good = mid
            else:
                bad = mid
    return points


def search_counts(
    visit: Callable[[float], Point], horizon: float, min_period: float, max_sends: int | None = None
) -> list[Point]:
    """Every point the periodic search evaluates: sample counts, not a grid of periods.

    ``N`` samples over ``[0, T]`` at the longest period that gives them, ``T / (N - 1)`` (``N = 1``:
    a period beyond the horizon), the last sample at ``T``. ``N = 1, 2, 3, 5, 9, ...`` until one
    meets the SPEC (or the period falls below ``min_period``, or past ``max_sends``), then a
    bisection on ``N`` between it and the last count that failed, so the answer is the fewest
    samples at which an aligned periodic sensor meets it (the best version of the baseline: a
    log grid of periods lands between the few periods that work when only a handful of samples
    are needed).
    """

    def period(n: int) -> float:
        return 2.0 * horizon if n == 1 else horizon / (n - 1)

    points: list[Point] = []
    # The most samples a period of at least min_period gives (round-off: a record's own reading period).
    n_max = max(1, int(np.floor(horizon / min_period * (1 + 1e-9))) + 1)
    bad, good, n = 0, None, 1
    while n <= n_max:
        points.append(visit(period(n)))
        if points[-1].meets:
            good = n
            break
        bad = n
        if n == n_max or (max_sends is not None and points[-1].sends > max_sends):
            break
        n = min(2 if n == 1 else 2 * n - 1, n_max)
    while good is not None and good - bad > 1:
        mid = (good + bad) // 2
        points.append(visit(period(mid)))
        if points[-1].meets:
            good = mid
        else:
            bad = mid
    return points


def _stalled(last: list[Point], spec: AccuracySpec) -> bool:
    """The last points are all valid, each sent more than the initial sample, and their worst ratio
    improved by less than 2 % over the run (with only the initial sample the band has not yet
    been reached: a smaller value will make the law send)."""
    if not all(p.valid and p.sends > 1 for p in last):
        return False
    ratios = [spec.worst_ratio(p.achieved) for p in last]
    return min(ratios[1:]) >= 0.98 * ratios[0]


def best_point(points: Iterable[Point], spec: AccuracySpec) -> Point | None:
    """The point meeting ``spec`` with the fewest transmissions (ties: the better accuracy)."""
    meeting = [p for p in points if p.meets]
    return min(meeting, key=lambda p: _key(p, spec)) if meeting else None


def _search(evs: dict[float | None, _Evaluator], fam: LawFamily, spec: AccuracySpec, coarse: int, refine: int,
            progress: Progress, max_sends: int | None) -> LawResult:  # fmt: skip
    """One law's search on every band's evaluator (``evs``: band -> evaluator); the best point over all."""
    points: list[Point] = []
    for ev in evs.values():
        lo, hi = fam.range(ev.design, ev.scenario)

        def visit(v: float, ev: _Evaluator = ev) -> Point:
            p = ev.point(fam, v, spec)
            progress(describe(p, spec))
            return p

        if fam.scale == "period":
            points += search_counts(visit, ev.scenario.horizon(ev.design), lo, max_sends)
        else:
            points += search_scalar(visit, lo, hi, coarse, refine, spec, max_sends)
    res = LawResult(fam.kind, fam.param, points)
    best = best_point(res.points, spec)
    if best is not None:
        ev = evs[best.input_band] if best.input_band in evs else next(iter(evs.values()))
        again = ev.point(fam, best.value, spec, fresh=True)  # the reported point, run once more
        res.best, res.verified = best, (again.sends, again.achieved, again.meets) == (best.sends, best.achieved, True)
    return res


def describe(p: Point, spec: AccuracySpec) -> str:
    """One progress line: ``absolute delta 0.01 (input band 2): 74 sends, x1 0.0093, x2 0.0084 (meets)``."""
    ach = ", ".join(f"{q.label} {a:.4g}" for q, a in zip(spec.requirements, p.achieved, strict=True))
    status = "meets" if p.meets else ("fails" if p.valid else f"not guaranteed: {p.note}")
    band = "" if p.input_band is None else f" (input band {p.input_band:.4g})"
    return f"{p.kind} {p.param} {p.value:.4g}{band}: {p.sends} sends, {ach} ({status})"


def default_bands(design: Design, scenario: Scenario) -> tuple[float, ...] | None:
    """The held-input bands ``etpo tune`` searches by default: on a record with inputs, for a design whose
    bounds declare the band they cover, that band times :data:`~etpo.shared.input_band.BAND_FACTORS` and the
    input's whole range (:func:`~etpo.shared.input_band.band_grid`); otherwise ``None`` (the design's own)."""
    held = None if design.uncertainty is None else design.uncertainty.input_band
    if not isinstance(scenario, Recorded) or held is None or not design.system.m:
        return None
    whole = scenario.input_range()
    return band_grid(held, whole) if whole > 0 else None


def tune(
    design: Design,
    spec: AccuracySpec,
    scenario: Scenario,
    laws: Iterable[str] = KINDS,
    progress: Progress | None = None,
    *,
    coarse: int = COARSE,
    refine: int = REFINE,
    mixed_rel: float = MIXED_REL,
    cache: dict[Any, Outcome] | None = None,
    max_sends: int | None = None,
    bands: Iterable[float] | None = None,
) -> TuneResult:
    """Search every law of ``laws`` for the fewest transmissions meeting ``spec`` on ``scenario``.

    Parameters
    ----------
    design : Design
        Plant, gain and initial bracket; its law is replaced by each searched law.
    spec : AccuracySpec
    scenario : Scenario
        :class:`Simulated` or :class:`Recorded`.
    laws : iterable of str
        Law kinds to search (default all of :data:`etpo.shared.laws.KINDS`).
    progress : callable, optional
        Called with one line per evaluated point.
    coarse, refine : int
        Points of the coarse grid and bisection steps.
    mixed_rel : float
        The ``mixed`` law's fixed relative half-width.
    cache : dict, optional
        Outcomes by design id, shared between calls (a benchmark's several accuracy levels).
    max_sends : int, optional
        Stop a law's descent past a point with more transmissions than this.
    bands : iterable of float, optional
        Held-input bands to search jointly with each law's parameter (:func:`default_bands`); each
        band's runs use the design with its bounds re-declared for it. ``None``: the design's own.

    Returns
    -------
    TuneResult
        ``ranking``: each law's best point, fewest transmissions first; ``tuned``: the design of
        the winner (None when no law meets ``spec``).

    Raises
    ------
    InputError
        An unknown law, ``coarse < 2`` or ``refine < 0``, a bad band, or bands for a design without bounds.
    """
    kinds = list(dict.fromkeys(laws))
    bad = [k for k in kinds if k not in FAMILIES]
    if bad or not kinds:
        raise InputError(f"unknown law {bad[0] if bad else '(none)'!r}: expected some of {', '.join(FAMILIES)}")
    if coarse < 2 or refine < 0:
        raise InputError(f"the search needs coarse >= 2 and refine >= 0, got {coarse}, {refine}")
    say = progress or (lambda _msg: None)
    shared = {} if cache is None else cache
    held = None if design.uncertainty is None else design.uncertainty.input_band
    grid = [held] if bands is None else sorted(dict.fromkeys(float(b) for b in bands))
    if not grid:
        raise InputError("the input band search needs at least one band")
    evs = {b: _Evaluator(design if b is None else with_input_band(design, b), scenario, mixed_rel, shared)
           for b in grid}  # fmt: skip
    results = {k: _search(evs, FAMILIES[k], spec, coarse, refine, say, max_sends) for k in kinds}
    ranking = sorted((r.best for r in results.values() if r.best is not None), key=lambda p: _key(p, spec))
    tuned = None
    if ranking:
        win = ranking[0]
        tuned = law_design(evs[win.input_band].design, win.kind, win.value, mixed_rel=mixed_rel)
    return TuneResult(spec, scenario.label, results, ranking, tuned)
