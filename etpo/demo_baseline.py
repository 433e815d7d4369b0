"""The demo's fair comparison: the run's law against periodic sampling at the same guaranteed accuracy.

Each example declares the accuracy a user would ask for (an ``etpo tune --accuracy`` SPEC) and
the law parameters ``etpo tune`` found for it (:data:`TUNED`; ``tests/test_demo_baseline.py``
checks them). After the run, :func:`compare` measures the accuracy the observer's *published*
estimates guarantee, then searches periodic sampling (offline, :func:`~etpo.design_tool.tune.tune`)
for the fewest samples that guarantee the same accuracy: the declared one when the run met it,
otherwise the one the run reached. It also simulates the paper's own law on the same scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.wire import EstimateMessage, EstimateStatus

__all__ = ["LAW_CHOICES", "TUNED", "Tuned", "compare", "law_for", "reached"]


@dataclass(frozen=True)
class Tuned:
    """An example's declared accuracy and, per law, the parameter ``etpo tune`` found for it."""

    accuracy: str
    params: dict[str, float]
    best: str
    #: The plant the sensor simulates (``etpo sensor --plant``) and the baseline is searched on.
    plant: str = "linear"


#: From ``etpo tune DESIGN --accuracy SPEC --laws KIND`` on each example's designed gain (2026-12-17).
TUNED: dict[str, Tuned] = {
    "academic": Tuned(
        "x1<=0.01@T/2,x2<=0.01@T/2",
        {"predictive": 0.003695, "absolute": 0.3331, "mixed": 0.3331, "periodic": 5.0},
        "predictive",
    ),
    "three-tank": Tuned(
        "y1<=0.01@T/2",
        {"predictive": 0.2004, "absolute": 0.2004, "mixed": 0.2004, "periodic": 800.0},
        "predictive",
    ),
    "three-tank-robust": Tuned(
        "y1<=0.01@T/2",
        {"predictive": 0.009502, "absolute": 0.00849, "mixed": 0.00849, "periodic": 400 / 473},
        "predictive",
        "nonlinear",
    ),
}
#: ``etpo demo --law``: ``best`` (the example's tuned winner) or a law kind; ``relative`` is the paper's.
LAW_CHOICES = ("best", "relative", "absolute", "mixed", "predictive", "periodic")


def law_for(example: str, law: str, design: Design) -> Design:
    """``design`` (the paper's law) with the demo's ``law``: the example's tuned parameter, or unchanged."""
    if law == "relative":
        return design
    from etpo.design_tool.tune import law_design

    tuned = TUNED[example]
    kind = tuned.best if law == "best" else law
    return law_design(design, kind, tuned.params[kind])


def reached(design: Design, spec: Any, estimates: list[EstimateMessage]) -> tuple[tuple[float, ...], bool]:
    """The accuracy the published estimates guarantee (:meth:`AccuracySpec.achieved` on the last
    estimate per time) and whether every estimate after the earliest settling time was guaranteed."""
    from etpo.demo_report import latest_per_time

    latest = latest_per_time(estimates)
    horizon = float(design.scenario.horizon)
    t = np.array([m.t for m in latest])
    values = spec.achieved(t, np.vstack([m.upper for m in latest]), np.vstack([m.lower for m in latest]),
                           design.system.C, horizon)  # fmt: skip
    settle = min(q.settle_time(horizon) for q in spec.requirements)
    ok = {EstimateStatus.GUARANTEED, EstimateStatus.ENDED}
    guaranteed = all(m.status in ok for m in latest if m.t >= settle)
    return values, guaranteed


def _describe(spec: Any, values: tuple[float, ...]) -> str:
    return ", ".join(f"{q.label} {v:.3g}" for q, v in zip(spec.requirements, values, strict=True))


def compare(example: str, run: Design, paper: Design, estimates: list[EstimateMessage]) -> dict[str, Any]:
    """The report's equal-accuracy numbers (keys in :data:`etpo.demo_report.REPORT_KEYS`)."""
    from etpo.design_tool.accuracy_spec import AccuracySpec
    from etpo.design_tool.tune import Simulated, tune

    spec = AccuracySpec.for_system(TUNED[example].accuracy, run.system)
    values, guaranteed = reached(run, spec, estimates)
    met = guaranteed and spec.met(values)
    # The baseline must guarantee what the run did: the declared accuracy if met, else what it reached.
    relaxed = (replace(q, bound=max(v, q.bound)) for q, v in zip(spec.requirements, values, strict=True))
    target = spec if met else AccuracySpec(tuple(relaxed))
    scenario = Simulated(plant=TUNED[example].plant)
    periodic = tune(run, target, scenario, ["periodic"]).winner
    paper_run = scenario.run(paper)
    paper_values = spec.achieved(paper_run.t, paper_run.upper, paper_run.lower, paper.system.C,
                                 float(paper.scenario.horizon))  # fmt: skip
    return {
        "accuracy": spec.text,
        "accuracy_reached": _describe(spec, values),
        "accuracy_met": bool(met),
        "baseline_accuracy": target.text,
        "periodic_equivalent": None if periodic is None else int(periodic.sends),
        "period": None if periodic is None else float(periodic.value),
        "paper_law_samples": int(paper_run.sends),
        "paper_law_accuracy": _describe(spec, paper_values),
        "paper_law_met": bool(paper_run.valid and spec.met(paper_values)),
    }
