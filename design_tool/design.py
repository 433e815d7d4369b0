"""Design a certified observer gain: solve (LMI or LP), polish, certify, and optionally maximise decay.

A result is returned only when :func:`etpo.design_tool.certificate.certify` passes on the polished
gain; otherwise :class:`~etpo.shared.errors.DesignError` names the failing checks. A failed
certificate is never a design.

Objectives
----------
``feasible``
    One solve of the paper's conditions (LMI) or of the copositive LP at ``sigma = 0``.
``decay``
    The largest ``sigma`` for which the conditions hold with ``A - L C + sigma I`` in place of
    ``A - L C``, and a small gain that reaches it. For fixed ``sigma`` both problems are convex;
    the feasible ``sigma`` form an interval ``[0, sigma*)`` (feasibility at ``sigma`` implies it
    at every smaller one), so ``sigma*`` is found by bisection. Every solve that passes the
    certificate at its ``sigma`` proves more: the certified decay rate ``d`` of its gain
    (``-abscissa(A - L C)``), and every ``sigma < d`` is feasible with that gain, so the lower
    end jumps to ``d``. The search stops when the bracket is below ``rtol`` of its upper end,
    which starts at the structural bound :func:`etpo.design_tool.structure.decay_upper_bound` (or
    ``max_decay`` when the bound is infinite: the gain can speed up every state without limit).
    Each step minimises a reweighted ``sum(W)`` (``sum(L)`` to first order); a last solve at
    ``(1 - rtol)`` of the best rate trades that slack for a smaller gain.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etpo.design_tool.certificate import DEFAULT_TOLERANCES, Certificate, Tolerances, certify
from etpo.design_tool.interval_certificate import IntervalCertificate
from etpo.design_tool.steps import SolverStep
from etpo.design_tool.structure import decay_upper_bound, gain_structure, polish_gain, time_scale
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.errors import DesignError, InputError
from etpo.shared.model import PositiveSystem
from etpo.shared.plant_file import PlantFile

__all__ = [
    "DEFAULT_DECAY_CAP",
    "METHODS",
    "OBJECTIVES",
    "DesignResult",
    "design_for_plant",
    "design_gain",
    "design_robust_gain",
    "make_design",
]

METHODS = ("lmi", "lp")
OBJECTIVES = ("feasible", "decay")
#: Without ``max_decay``, an unbounded decay search stops at this multiple of ``max_i |A_ii|``.
DEFAULT_DECAY_CAP = 10.0
_MAX_STEPS = 40


@dataclass(frozen=True, eq=False)
class DesignResult:
    """A certified gain and everything known about it.

    Attributes
    ----------
    method, objective : str
    L : (n, r) ndarray
        The gain, ``L >= 0``.
    P : (n,) ndarray or None
        Diagonal of ``P`` (LMI); ``None`` for the LP.
    Q : (n,) ndarray
        Diagonal of ``Q`` (LMI) or the copositive vector ``q`` (LP), scaled to ``max = 1``.
    W : (n, r) ndarray
        ``diag(Q) L``.
    lam : float
        Smallest ``lambda`` of Theorem 1's ``Q A - W C + lambda Q >= 0``: ``max_i -(A - L C)_ii``.
    zeno_bound : float
        Theorem 2's ``alpha / ((alpha + 1) ||A||_2)`` in seconds (see docs/design.md: its proof
        has a gap).
    decay_rate : float
        Certified decay rate of the unforced error ``e' = (A - L C) e``.
    sigma : float
        The rate the final solve imposed and the certificate re-checked (0 for ``feasible``).
    spectral_abscissa : float
        ``max Re eig(A - L C)`` (copositive upper bound on large plants).
    solver, status : str
        Solver name and version, and its status on the final solve.
    seconds : float
        Wall time of the whole design, solves and certificates.
    solves : int
        Number of solver calls (1 for ``feasible``).
    certificate : Certificate
    notes : tuple of str
        Findings about the result (what limits the decay rate, a cap that was hit).
    interval : IntervalCertificate or None
        For a robust gain (:func:`design_robust_gain`): which of ``A_lo - L C`` Metzler and
        ``A_hi - L C`` Hurwitz passed, with margins.
    """

    method: str
    objective: str
    L: np.ndarray
    P: np.ndarray | None
    Q: np.ndarray
    W: np.ndarray
    lam: float
    zeno_bound: float
    decay_rate: float
    sigma: float
    spectral_abscissa: float
    solver: str
    status: str
    seconds: float
    solves: int
    certificate: Certificate
    notes: tuple[str, ...] = field(default_factory=tuple)
    interval: IntervalCertificate | None = None

    @property
    def feasible(self) -> bool:
        """Always ``True``: a result exists only when its certificate passed."""
        return self.certificate.ok

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the ``--json`` output of ``etpo design``)."""
        return {
            "feasible": self.feasible,
            "method": self.method,
            "objective": self.objective,
            "L": self.L.tolist(),
            "P": None if self.P is None else self.P.tolist(),
            "Q": self.Q.tolist(),
            "W": self.W.tolist(),
            "lambda": self.lam,
            "zeno_bound": self.zeno_bound,
            "decay_rate": self.decay_rate,
            "sigma": self.sigma,
            "spectral_abscissa": self.spectral_abscissa,
            "solver": self.solver,
            "status": self.status,
            "seconds": self.seconds,
            "solves": self.solves,
            "checks": dict(self.certificate.checks),
            "certificate": self.certificate.as_dict(),
            "notes": list(self.notes),
            **({"interval_certificate": self.interval.as_dict()} if self.interval is not None else {}),
        }


@dataclass(frozen=True)
class _Candidate:
    step: SolverStep
    L: np.ndarray
    W: np.ndarray
    cert: Certificate


def _plant_check(system: PositiveSystem, law: EventLawConfig) -> Certificate:
    """Certificate of ``L = 0`` (default margins): tells whether ``A`` is Hurwitz (Theorem 1 needs it)."""
    cert = certify(system, np.zeros((system.n, system.r)), law)
    if not cert.checks["hurwitz"]:
        shown = "unknown" if cert.spectral_abscissa is None else f"{cert.spectral_abscissa:.6g}"
        raise DesignError(
            f"A of {system.name!r} is not Hurwitz (spectral abscissa {shown}): the plant part of the "
            "augmented system [x; e] cannot be asymptotically stable, so no gain satisfies Theorem 1 "
            "(the paper's Assumption 1 requires a stable plant)"
        )
    return cert


def design_gain(
    system: PositiveSystem,
    law: EventLawConfig,
    *,
    method: str = "lmi",
    objective: str = "feasible",
    max_decay: float | None = None,
    rtol: float | None = None,
    solver: str | None = None,
    tol: Tolerances = DEFAULT_TOLERANCES,
    progress: Callable[[str], None] | None = None,
) -> DesignResult:
    """Design and certify an observer gain for ``system`` under the event law ``law``.

    Parameters
    ----------
    system : PositiveSystem
    law : EventLawConfig
        ``alpha, beta`` enter the LMI through ``gamma = alpha beta + beta - 1`` and Theorem 2.
    method : {"lmi", "lp"}
    objective : {"feasible", "decay"}
    max_decay : float, optional
        Upper end of the decay search when the structure does not bound it (default
        :data:`DEFAULT_DECAY_CAP` ``* max_i |A_ii|``); also caps a finite bound.
    rtol : float, optional
        Relative width of the final decay bracket: default 1e-3 for the LP and 1e-2 for the LMI,
        whose solvers lose accuracy as ``sigma`` nears its supremum (the Lyapunov matrices
        become ill-conditioned there).
    solver : str, optional
        SDP solver for ``lmi`` (``"CLARABEL"`` or ``"SCS"``); default by size.
    tol : Tolerances
        Certificate margins.
    progress : callable, optional
        Receives one line per solve.

    Raises
    ------
    InputError
        Unknown method or objective, bad ``max_decay``.
    DesignError
        ``A`` is not Hurwitz, the problem is too large for the LMI, or no solve passed the
        certificate (the message lists the failing checks and the solver status).
    """
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if objective not in OBJECTIVES:
        raise InputError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if max_decay is not None and not (np.isfinite(max_decay) and max_decay > 0):
        raise InputError(f"max_decay must be a positive number, got {max_decay}")
    if rtol is None:
        rtol = 1e-2 if method == "lmi" else 1e-3
    if not 0 < rtol < 1:
        raise InputError(f"rtol must lie in (0, 1), got {rtol}")
    # Imported here: cvxpy takes a second to import and the LP path does not need it.
    if method == "lmi":
        from etpo.design_tool.lmi import LmiProblem as Problem
    else:
        from etpo.design_tool.lp import LpProblem as Problem
    t0 = time.perf_counter()
    A, C = system.A, system.C
    plant = _plant_check(system, law)
    structure = gain_structure(A, C)
    problem: Any = Problem(A, C, law.gamma, structure, solver) if method == "lmi" else Problem(A, C, structure)
    solves = 0
    last: dict[str, Any] = {}

    def attempt(sigma: float, weights: np.ndarray | None) -> _Candidate | None:
        found = attempt_once(sigma, weights)
        if found is None and weights is not None:
            # The gain objective only picks a point; a failure may be numerical, so ask for any point.
            found = attempt_once(sigma, None)
        return found

    def attempt_once(sigma: float, weights: np.ndarray | None) -> _Candidate | None:
        nonlocal solves
        step = problem.solve(sigma, gain_weights=weights)
        solves += 1
        last["status"] = step.status
        if not step.usable or step.L is None or step.Q is None:
            last["why"] = f"solver status {step.status}"
            _say(progress, f"  {method} sigma={sigma:.6g}: {step.status} ({step.seconds:.2f} s)")
            return None
        L = polish_gain(A, C, step.L, structure)
        W = step.Q[:, None] * L
        if method == "lmi":
            cert = certify(system, L, law, P=step.P, Q=step.Q, W=W, sigma=sigma, tol=tol)
        else:
            cert = certify(system, L, law, q=step.Q, sigma=sigma, tol=tol)
        verdict = "certified" if cert.ok else "certificate failed"
        _say(progress, f"  {method} sigma={sigma:.6g}: {step.status}, {verdict} ({step.seconds:.2f} s)")
        if not cert.ok:
            last["why"] = f"solver status {step.status}, but the certificate failed: " + "; ".join(cert.failures)
            return None
        return _Candidate(step, L, W, cert)

    notes: list[str] = []
    if objective == "feasible":
        best = attempt(0.0, None)
    else:
        best, note = _maximise_decay(system, structure, plant, max_decay, rtol, attempt)
        notes.extend([note] if note else [])
        if best is None:  # no step passed: fall back to the paper's problem
            best = attempt(0.0, None)
    if best is None:
        raise DesignError(f"{method} design failed ({problem.label}): {last.get('why', 'no solution')}")
    cert = best.cert
    return DesignResult(
        method=method,
        objective=objective,
        L=best.L,
        P=best.step.P,
        Q=best.step.Q,
        W=best.W,
        lam=cert.lam,
        zeno_bound=float(cert.zeno_bound) if cert.zeno_bound is not None else float("nan"),
        decay_rate=_rate(best),
        sigma=best.step.sigma,
        spectral_abscissa=float(cert.spectral_abscissa) if cert.spectral_abscissa is not None else float("nan"),
        solver=problem.label,
        status=best.step.status,
        seconds=time.perf_counter() - t0,
        solves=solves,
        certificate=cert,
        notes=tuple(notes),
    )


def _maximise_decay(
    system: PositiveSystem,
    structure: Any,
    plant: Certificate,
    max_decay: float | None,
    rtol: float,
    attempt: Callable[[float, np.ndarray | None], _Candidate | None],
) -> tuple[_Candidate | None, str | None]:
    """Bisection on ``sigma`` (see the module docstring); ``None`` when no solve passed.

    ``L = 0`` is admissible, so the plant's own certified rate starts the bracket without a solve.
    """
    A, C = system.A, system.C
    bound = decay_upper_bound(A, C, structure)
    cap = max_decay if max_decay is not None else DEFAULT_DECAY_CAP * time_scale(A)
    hi = min(bound, cap)
    lo = float(plant.decay_rate or 0.0)
    best: _Candidate | None = None
    for _ in range(_MAX_STEPS):
        if hi - lo <= rtol * hi:
            break
        mid = 0.5 * (lo + hi)
        # No weights before the first candidate: sum(W) is not sum(L) until some q is known.
        cand = attempt(mid, None if best is None else _gain_weights(best, structure))
        if cand is None:
            hi = mid
        else:
            best = cand
            lo = max(mid, min(_rate(cand), hi))
    # The bracket is closed: spend up to rtol of the rate on a smaller gain (reweighted once more).
    target = max(best.step.sigma if best else 0.0, min(lo, hi) * (1.0 - rtol))
    if best is None:
        best = attempt(target, None)
    if best is not None and np.sum(best.L) > 0:
        cand = attempt(target, _gain_weights(best, structure))
        if cand is not None and np.sum(cand.L) < np.sum(best.L):
            best = cand
    note = _decay_note(system, structure, bound, cap, _rate(best), rtol) if best is not None else None
    return best, note


def _gain_weights(c: _Candidate, structure: Any) -> np.ndarray:
    """``1 / q_i`` per free entry: then ``sum_e w_e W_e = sum_e L_e`` at the previous ``q``.

    The objective in ``W = Q L`` is linear, ``sum(L)`` is not; reweighting by the last solution
    (iteratively reweighted, as in l1 minimisation) steers the solver to the small-gain vertex.
    Clipped to a dynamic range of ``1e4`` and scaled to ``max = 1``: interior-point solvers
    misreport infeasibility when the objective dwarfs the constraints.
    """
    q = np.asarray(c.step.Q, dtype=float)
    w = np.clip(float(np.max(q)) / np.maximum(q[structure.rows], 1e-300), 1.0, 1e4)
    return w / np.max(w) if w.size else w


def _rate(c: _Candidate) -> float:
    return float(c.cert.decay_rate) if c.cert.decay_rate is not None else c.step.sigma


def _say(progress: Callable[[str], None] | None, msg: str) -> None:
    if progress is not None:
        progress(msg)


def _decay_note(
    system: PositiveSystem, structure: Any, bound: float, cap: float, rate: float, rtol: float
) -> str | None:
    """Explain what stopped the decay search, when it stopped at a known limit."""
    if bound <= cap and rate >= bound * (1 - 10 * rtol):
        diag = system.A.diagonal() if hasattr(system.A, "diagonal") else np.diag(system.A)
        own = np.zeros(system.n, dtype=bool)
        own[structure.rows[np.asarray(system.C)[structure.cols, structure.rows] > 0]] = True
        slow = [i for i in range(system.n) if not own[i] and np.isclose(-diag[i], bound)]
        who = ", ".join(system.state_names[i] for i in slow[:5]) or "the slowest state"
        return (
            f"decay rate {rate:.6g} is at the structural limit {bound:.6g}: {who} decays at its own rate "
            "whatever the gain (no gain entry reaches it without making A - L C non-Metzler)"
        )
    if bound > cap and rate >= cap * (1 - 10 * rtol):
        return (
            f"decay rate reached the cap max_decay = {cap:.6g}: the gain can speed up every state without "
            "bound, so the search stops there (raise --max-decay for a faster, higher-gain observer)"
        )
    return None


def design_robust_gain(
    plant_file: PlantFile,
    law: EventLawConfig,
    *,
    method: str = "lp",
    objective: str = "feasible",
    solver: str | None = None,
    tol: Tolerances = DEFAULT_TOLERANCES,
    progress: Callable[[str], None] | None = None,
) -> DesignResult:
    """A gain for the declared interval model (:func:`~etpo.design_tool.interval_design.design_interval_gain`,
    the LP, or the LMI on ``A_hi`` with its Metzler rows on ``A_lo``).

    ``L >= 0`` with ``A_lo - L C`` Metzler and ``A_hi - L C`` Hurwitz makes both halves of the robust
    bracket cooperative and stable for every model in the bounds (docs/design.md, "Robust bracket");
    the nominal ``A`` lies in the bounds, so the nominal certificate (:func:`certify`) passes too and
    is what the result carries, with the interval certificate in :attr:`DesignResult.interval`.

    Raises
    ------
    DesignError
        When no gain passes the interval certificate (the message names the matrix and entry).
    """
    from etpo.design_tool.interval_design import design_interval_gain

    bounds = plant_file.uncertainty
    if bounds is None:
        raise InputError("a robust gain needs declared bounds ([uncertainty] in the plant file)")
    t0 = time.perf_counter()
    system = plant_file.system
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    found = design_interval_gain(
        bounds.A_lo, bounds.A_hi, system.C, objective=objective, method=method, gamma=law.gamma, solver=solver
    )
    _say(progress, f"  interval {method}: {found.solves} solve(s), sigma = {found.sigma:.6g}")
    L = found.L
    cert = certify(system, L, law, sigma=0.0, tol=tol)
    if not cert.ok:  # cannot happen when the nominal model lies in the bounds; never publish it if it does
        raise DesignError("the robust gain fails the nominal certificate: " + "; ".join(cert.failures))
    q = np.ones(system.n)
    rate = -found.certificate.spectral_abscissa
    return DesignResult(
        method=method,
        objective=objective,
        L=L,
        P=None,
        Q=q,
        W=q[:, None] * L,
        lam=cert.lam,
        zeno_bound=float(cert.zeno_bound) if cert.zeno_bound is not None else float("nan"),
        decay_rate=float(rate),
        sigma=found.sigma,
        spectral_abscissa=found.certificate.spectral_abscissa,
        solver="interval LP (HiGHS)" if method == "lp" else "interval LMI (cvxpy)",
        status=found.status,
        seconds=time.perf_counter() - t0,
        solves=found.solves,
        certificate=cert,
        notes=(
            f"robust gain for the interval model ({method}): A_lo - L C Metzler and A_hi - L C Hurwitz, so both "
            "halves of the bracket are cooperative and stable for every model in the bounds; decay_rate "
            "and spectral_abscissa are those of A_hi - L C",
        ),
        interval=found.certificate,
    )


def design_for_plant(
    plant_file: PlantFile,
    law: EventLawConfig,
    *,
    method: str = "lmi",
    objective: str = "feasible",
    max_decay: float | None = None,
    solver: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> DesignResult:
    """The gain ``etpo design`` makes for a plant file: :func:`design_robust_gain` when it declares
    bounds that need the robust observer (the interval LP or LMI), else :func:`design_gain`."""
    bounds = plant_file.uncertainty
    if bounds is not None and bounds.needs_robust_observer:
        return design_robust_gain(plant_file, law, method=method, objective=objective, solver=solver, progress=progress)
    return design_gain(
        plant_file.system,
        law,
        method=method,
        objective=objective,
        max_decay=max_decay,
        solver=solver,
        progress=progress,
    )


def make_design(plant_file: PlantFile, law: EventLawConfig, result: DesignResult) -> Design:
    """The runnable design (plant, scenario, event law, gain) for a certified result."""
    cert = result.certificate.as_dict()
    record: dict[str, Any] = {
        "ok": cert["ok"],
        "checks": cert["checks"],
        "lambda": result.lam,
        "zeno_bound": result.zeno_bound,
        "decay_rate": result.decay_rate,
        "sigma": result.sigma,
        "spectral_abscissa": result.spectral_abscissa,
        "lmi_max_eig": cert["lmi_max_eig"],
        "hurwitz_method": cert["hurwitz_method"],
        "solver": result.solver,
        "status": result.status,
        "seconds": result.seconds,
    }
    if plant_file.system.n <= 400:
        record["P"] = None if result.P is None else result.P.tolist()
        record["Q"] = result.Q.tolist()
    if result.interval is not None:
        record["interval"] = result.interval.as_dict()
    # The physical parameters travel with the design so a sensor can run the nonlinear plant.
    physical = {"three_tank": dict(plant_file.raw["three_tank"])} if plant_file.tank is not None else {}
    bounds = plant_file.uncertainty
    robust = bounds if bounds is not None and bounds.needs_robust_observer else None
    if robust is not None and result.interval is None:
        raise DesignError("the plant declares bounds: its design needs a robust gain (design_robust_gain)")
    return Design(
        plant_file.system,
        plant_file.scenario,
        law,
        result.L,
        result.method,
        result.objective,
        record,
        physical,
        robust,
        plant_file.predictor,
    )
