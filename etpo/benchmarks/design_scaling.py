"""Design time against plant size: the Theorem 1 LMI (cvxpy) and the copositive LP (HiGHS).

Plants are random sparse compartmental networks: each state has on average three outgoing
flows of random size, its diagonal entry is minus its outflow minus a random leak (so ``A`` is
Metzler and Hurwitz), and ``max(1, n / 20)`` single-state sensors are spread at random. The time
is that of :func:`etpo.design_tool.design.design_gain`: structure, every solver call, polishing and
the independent certificate (imports, a warm-up call and plant construction excluded).

Target: the LP design of a 5000-state sparse plant in under 5 s on the 2-core machine
(``etpo bench design``; the table is :func:`etpo.benchmarks.tables.design_scaling_text`).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp

from etpo.design_tool.design import design_gain
from etpo.shared.design_file import EventLawConfig
from etpo.shared.errors import DesignError
from etpo.shared.model import PositiveSystem

__all__ = [
    "LMI_DECAY_MAX",
    "LMI_SIZES",
    "LP_SIZES",
    "OBJECTIVES",
    "QUICK_LMI_MAX",
    "QUICK_LP_MAX",
    "TARGET_N",
    "TARGET_SECONDS",
    "random_plant",
    "run_case",
    "run_design_scaling",
]

LMI_SIZES = [5, 10, 20, 50, 100, 200]
LP_SIZES = [10, 100, 1000, 2000, 5000]
OBJECTIVES = ("feasible", "decay")
#: ``--quick`` keeps the sizes up to these.
QUICK_LMI_MAX, QUICK_LP_MAX = 20, 1000
#: The decay objective runs a bisection (several solves); the LMI one is timed up to this size.
LMI_DECAY_MAX = 50
TARGET_N, TARGET_SECONDS = 5000, 5.0
_LAW = EventLawConfig(0.3, 1.5)


def random_plant(n: int, seed: int, *, sparse: bool) -> PositiveSystem:
    """A random sparse Metzler Hurwitz plant with ``max(1, n // 20)`` single-state sensors.

    Parameters
    ----------
    n : int
        Number of states.
    seed : int
        Seed of the random generator (the benchmark uses ``n``: the same plant every run).
    sparse : bool
        Give ``A`` as a scipy sparse array (the LP path) or dense (the LMI path).

    Returns
    -------
    PositiveSystem
    """
    rng = np.random.default_rng(seed)
    off = sp.random_array((n, n), density=min(1.0, 3.0 / n), rng=rng, format="csr")
    off.setdiag(0.0)
    off.eliminate_zeros()
    leak = rng.uniform(0.1, 1.0, n)
    A = sp.csr_array(off - sp.diags_array(np.asarray(off.sum(axis=1)).ravel() + leak))
    r = max(1, n // 20)
    C = np.zeros((r, n))
    C[np.arange(r), rng.choice(n, r, replace=False)] = 1.0
    return PositiveSystem(A if sparse else A.toarray(), C, name=f"random{n}", warn=False)


def run_case(method: str, n: int, objective: str) -> dict[str, Any]:
    """Time one design; a design that fails is a row with ``error`` instead of the solver columns."""
    system = random_plant(n, seed=n, sparse=method == "lp")
    t0 = time.perf_counter()
    row: dict[str, Any] = {"method": method, "n": n, "objective": objective}
    try:
        r = design_gain(system, _LAW, method=method, objective=objective)
    except DesignError as exc:
        return row | {"seconds": time.perf_counter() - t0, "error": str(exc)}
    return row | {
        "seconds": time.perf_counter() - t0,
        "solver": r.solver,
        "status": r.status,
        "solves": r.solves,
        "decay": r.decay_rate,
        "hurwitz": r.certificate.hurwitz_method,
        "ok": bool(r.certificate.ok),
    }


def run_design_scaling(
    lmi_sizes: Sequence[int],
    lp_sizes: Sequence[int],
    objectives: Sequence[str],
    progress: Callable[[str], None],
) -> dict[str, Any]:
    """Every (method, size, objective) case; the LMI decay objective only up to :data:`LMI_DECAY_MAX`.

    Returns
    -------
    dict
        ``rows`` (one per case, :func:`run_case`), ``target`` (the LP feasibility design at
        :data:`TARGET_N` states against :data:`TARGET_SECONDS`, ``None`` when not run), ``law``
        and ``ok`` (every design succeeded and was certified; a missed time target is reported, not
        a failure, as before the move).
    """
    cases = [("lmi", n, o) for o in objectives for n in lmi_sizes if o == "feasible" or n <= LMI_DECAY_MAX]
    cases += [("lp", n, o) for o in objectives for n in lp_sizes]
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # Warm-up: the first cvxpy and HiGHS calls pay one-off lazy imports (about 1 s), not design time.
        for method in ("lmi", "lp"):
            run_case(method, 3, "feasible")
        for k, (method, n, objective) in enumerate(cases, 1):
            row = run_case(method, n, objective)
            progress(f"design [{k}/{len(cases)}] {method} n={n} {objective}: {row['seconds']:.2f} s")
            rows.append(row)
    target = next(
        (r for r in rows if r["method"] == "lp" and r["n"] == TARGET_N and r["objective"] == "feasible"), None
    )
    verdict = None
    if target is not None:
        met = "error" not in target and target["seconds"] < TARGET_SECONDS
        verdict = {"n": TARGET_N, "seconds": target["seconds"], "limit_seconds": TARGET_SECONDS, "met": met}
    ok = all("error" not in r and r["ok"] for r in rows)
    return {"law": {"alpha": _LAW.alpha, "beta": _LAW.beta}, "rows": rows, "target": verdict, "ok": ok}
