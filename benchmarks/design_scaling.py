"""Design time against plant size: the Theorem 1 LMI (cvxpy) and the copositive LP (HiGHS).

Plants are random sparse compartmental networks: each state has on average three outgoing
flows of random size, its diagonal entry is minus its outflow minus a random leak (so ``A`` is
Metzler and Hurwitz), and ``max(1, n / 20)`` single-state sensors are spread at random. The time
is that of :func:`etpo.design_tool.design.design_gain`: structure, every solver call, polishing and
the independent certificate (imports, a warm-up call and plant construction excluded).

Target: the LP design of a 5000-state sparse plant in under 5 s on the 2-core machine.

Usage::

    python benchmarks/design_scaling.py                  # full run (several minutes)
    python benchmarks/design_scaling.py --quick          # small sizes only
    python benchmarks/design_scaling.py --lmi 5,50 --lp 10,5000 --objectives feasible

Progress goes to stderr, the table to stdout.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from etpo.design_tool.design import design_gain  # noqa: E402
from etpo.shared.design_file import EventLawConfig  # noqa: E402
from etpo.shared.errors import DesignError  # noqa: E402
from etpo.shared.model import PositiveSystem  # noqa: E402

LMI_SIZES = [5, 10, 20, 50, 100, 200]
LP_SIZES = [10, 100, 1000, 2000, 5000]
#: The decay objective runs a bisection (several solves); the LMI one is timed up to this size.
LMI_DECAY_MAX = 50
TARGET_N, TARGET_SECONDS = 5000, 5.0


def random_plant(n: int, seed: int, *, sparse: bool) -> PositiveSystem:
    """A random sparse Metzler Hurwitz plant with ``max(1, n // 20)`` single-state sensors."""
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


def run_case(method: str, n: int, objective: str, law: EventLawConfig) -> dict:
    system = random_plant(n, seed=n, sparse=method == "lp")
    t0 = time.perf_counter()
    try:
        r = design_gain(system, law, method=method, objective=objective)
    except DesignError as exc:
        return {
            "method": method,
            "n": n,
            "objective": objective,
            "seconds": time.perf_counter() - t0,
            "error": str(exc),
        }
    return {
        "method": method,
        "n": n,
        "objective": objective,
        "seconds": time.perf_counter() - t0,
        "solver": r.solver,
        "status": r.status,
        "solves": r.solves,
        "decay": r.decay_rate,
        "hurwitz": r.certificate.hurwitz_method,
        "ok": r.certificate.ok,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="lmi n <= 20, lp n <= 1000")
    p.add_argument("--lmi", help=f"comma-separated LMI sizes (default {','.join(map(str, LMI_SIZES))})")
    p.add_argument("--lp", help=f"comma-separated LP sizes (default {','.join(map(str, LP_SIZES))})")
    p.add_argument("--objectives", default="feasible,decay", help="feasible,decay (default both)")
    args = p.parse_args(argv)
    lmi_sizes = [int(s) for s in args.lmi.split(",")] if args.lmi else LMI_SIZES
    lp_sizes = [int(s) for s in args.lp.split(",")] if args.lp else LP_SIZES
    if args.quick:
        lmi_sizes = [n for n in lmi_sizes if n <= 20]
        lp_sizes = [n for n in lp_sizes if n <= 1000]
    objectives = [o for o in args.objectives.split(",") if o]
    law = EventLawConfig(0.3, 1.5)
    cases = [("lmi", n, o) for o in objectives for n in lmi_sizes if o == "feasible" or n <= LMI_DECAY_MAX]
    cases += [("lp", n, o) for o in objectives for n in lp_sizes]
    rows = []
    warnings.simplefilter("ignore")
    # Warm-up: the first cvxpy and HiGHS calls pay one-off lazy imports (about 1 s), not design time.
    for method in ("lmi", "lp"):
        run_case(method, 3, "feasible", law)
    for k, (method, n, objective) in enumerate(cases, 1):
        print(f"[{k}/{len(cases)}] {method} n={n} {objective} ...", file=sys.stderr, flush=True)
        row = run_case(method, n, objective, law)
        print(f"[{k}/{len(cases)}] {method} n={n} {objective}: {row['seconds']:.2f} s", file=sys.stderr, flush=True)
        rows.append(row)
    print(
        f"{'method':<6} {'n':>5} {'objective':<9} {'seconds':>8} {'solves':>6}  {'solver':<32} {'status':<18} "
        f"{'decay':>9}  certificate"
    )
    for r in rows:
        if "error" in r:
            print(f"{r['method']:<6} {r['n']:>5} {r['objective']:<9} {r['seconds']:>8.2f}  FAILED: {r['error']}")
            continue
        print(
            f"{r['method']:<6} {r['n']:>5} {r['objective']:<9} {r['seconds']:>8.2f} {r['solves']:>6}  "
            f"{r['solver']:<32} {r['status']:<18} {r['decay']:>9.4g}  {'ok' if r['ok'] else 'FAILED'} ({r['hurwitz']})"
        )
    target = [r for r in rows if r["method"] == "lp" and r["n"] == TARGET_N and r["objective"] == "feasible"]
    if target:
        t = target[0]["seconds"]
        verdict = "met" if t < TARGET_SECONDS and "error" not in target[0] else "MISSED"
        print(f"target: lp n={TARGET_N} feasible design in {t:.2f} s (< {TARGET_SECONDS:g} s): {verdict}")
    return 0 if all("error" not in r and r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
