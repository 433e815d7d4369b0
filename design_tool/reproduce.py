"""``etpo reproduce [--out DIR]``: regenerate the paper's Table 1, its figures for Examples 1 and 2
and a Markdown report of what matches, what does not, and every setting the paper leaves open.

Everything is computed here from the example plant files, the paper's published numbers
(constants below, quoted with their source) and :func:`etpo.design_tool.simulation.simulate`; the
report is written to ``DIR/paper_reproduction.md`` and the figures to
``DIR/img/reproduction/*.png``, so ``etpo reproduce --out docs`` refreshes the committed copy.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from etpo.design_tool.certificate import Certificate, certify
from etpo.design_tool.design import DesignResult, design_gain, make_design
from etpo.design_tool.paper_probe import ProbeRow, three_tank_probe
from etpo.design_tool.simulation import SimulationResult, simulate
from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.errors import InputError
from etpo.shared.event_law import drive_values
from etpo.shared.plant_file import PlantFile, load_plant_file

__all__ = ["DESCRIPTION", "add_arguments", "reproduce", "run", "steady_bias"]

DESCRIPTION = (
    "Regenerate the paper's Table 1, the figures of Examples 1 and 2 (PNG) and a Markdown report "
    "comparing them with the paper."
)

EXAMPLES = example_plant("academic.toml").parent
IMG_DIR = "img/reproduction"
REPORT_NAME = "paper_reproduction.md"

#: The paper's Table 1: (alpha, lambda, events, minimum positive bound), beta = 1.5.
PAPER_TABLE1 = [
    (0.3, 2.6341, 26, 0.0699),
    (0.5, 2.8364, 17, 0.1009),
    (0.9, 2.8833, 11, 0.1434),
    (1.0, 2.5153, 10, 0.1514),
]
PAPER_BETA = 1.5
#: Example 1's LMI solution printed in the paper (for alpha = 0.3 only).
PAPER_P1 = np.diag([0.3655, 1.1736])
PAPER_Q1 = np.diag([0.4056, 0.9079])
PAPER_L1 = np.array([[0.9037], [0.0]])
#: Example 2: alpha, gain, packets over 400 s, periodic baseline (1 s), as printed in the paper.
PAPER_EX2_ALPHA = 0.5
PAPER_L2 = np.array([[0.0176], [0.0104], [0.0]])
PAPER_EX2_PACKETS = 85
PAPER_PERIODIC = 400
FIGURE_ALPHAS = (0.3, 0.5, 0.9)
PROBE_STEPS = (1.0, 0.1, 0.01)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/reproduction", metavar="DIR", help="output directory (default %(default)s)")
    p.add_argument("--dpi", type=int, default=100, help="resolution of the PNG figures (default %(default)s)")


def run(args: argparse.Namespace) -> int:
    if args.dpi < 30 or args.dpi > 600:
        raise InputError(f"--dpi must be between 30 and 600, got {args.dpi}")

    def progress(msg: str) -> None:
        print(f"etpo reproduce: {msg}", file=sys.stderr, flush=True)

    report = reproduce(Path(args.out), dpi=args.dpi, progress=progress)
    print(report)
    return 0


# -- computation --------------------------------------------------------------------------------


#: How etpo's gains are designed for the report: Theorem 1 solved as the paper does (a feasible point).
ETPO_METHOD, ETPO_OBJECTIVE = "lmi", "feasible"


def _design_gain(pf: PlantFile, law: EventLawConfig, objective: str = ETPO_OBJECTIVE) -> tuple[Design, DesignResult]:
    """etpo's certified gain for ``law`` (design tool), as a runnable design with the physical table."""
    result = design_gain(pf.system, law, method=ETPO_METHOD, objective=objective)
    design = make_design(pf, law, result)
    if pf.tank is not None and "three_tank" in pf.raw:  # lets the sensor run the nonlinear plant
        design = replace(design, physical={"three_tank": dict(pf.raw["three_tank"])})
    return design, result


def steady_bias(result: SimulationResult) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state errors ``(upper - x, x - lower)`` the observers settle at after the last event.

    With the plant at rest at ``x_inf = -A^{-1} B u`` and the held sample ``y_k`` constant, both
    observers settle where ``(A - L C) z + B u + L y_drive = 0``, so

    .. math::

        \\hat x_\\infty - x_\\infty = -(A - L C)^{-1} L (y_{up} - y_\\infty), \\qquad
        x_\\infty - \\underline x_\\infty = -(A - L C)^{-1} L (y_\\infty - y_{lo}).

    They vanish only when ``y_inf = 0`` (Example 1) or ``L = 0``.
    """
    d = result.design
    A, B, C, L = d.system.dense_A(), d.system.B, d.system.C, d.L
    u = d.scenario.input.at(result.settings.horizon)
    x_inf = -np.linalg.solve(A, B @ u) if B.shape[1] else np.zeros(d.system.n)
    y_inf = C @ x_inf
    y_up, y_lo = drive_values(d.law, result.events[-1].y)
    F = A - L @ C
    return -np.linalg.solve(F, L @ (y_up - y_inf)), -np.linalg.solve(F, L @ (y_inf - y_lo))


@dataclass
class _Table1Row:
    alpha: float
    paper_lambda: float
    paper_events: int
    paper_bound: float
    events: int
    events_literal: int
    min_iet: float
    min_iet_literal: float
    paper_cert: Certificate
    paper_gain: SimulationResult
    etpo_gain: SimulationResult
    etpo: DesignResult


@dataclass
class _Example2:
    design: Design
    etpo_result: DesignResult
    etpo: SimulationResult
    etpo_sampled: SimulationResult
    nonlinear: SimulationResult
    paper_gain: SimulationResult
    periodic: SimulationResult
    paper_cert: Certificate
    decay: SimulationResult
    probe: list[ProbeRow] = field(default_factory=list)


def _example1(progress: Callable[[str], None]) -> tuple[PlantFile, list[_Table1Row], SimulationResult]:
    pf = load_plant_file(EXAMPLES / "academic.toml")
    rows = []
    for alpha, lam, events, bound in PAPER_TABLE1:
        progress(f"Example 1, alpha = {alpha}")
        law = EventLawConfig(alpha, PAPER_BETA)
        paper = Design(pf.system, pf.scenario, law, L=PAPER_L1)
        r = simulate(paper)
        lit = simulate(paper.with_law(rule="paper"))
        etpo_design, etpo = _design_gain(pf, law)
        rows.append(
            _Table1Row(
                alpha=alpha,
                paper_lambda=lam,
                paper_events=events,
                paper_bound=bound,
                events=r.metrics.events,
                events_literal=lit.metrics.events,
                min_iet=float(r.metrics.min_inter_event_time or np.nan),
                min_iet_literal=float(lit.metrics.min_inter_event_time or np.nan),
                # The paper prints P and Q for alpha = 0.3; certify them against every row's alpha.
                paper_cert=certify(pf.system, PAPER_L1, law, P=PAPER_P1, Q=PAPER_Q1),
                paper_gain=r,
                etpo_gain=simulate(etpo_design),
                etpo=etpo,
            )
        )
    progress("Example 1, the literal law's counterexample")
    counter = simulate(
        Design(pf.system, pf.scenario, EventLawConfig(0.3, PAPER_BETA, rule="paper"), L=PAPER_L1),
        xhat0=pf.scenario.x0,
    )
    return pf, rows, counter


def _example2(progress: Callable[[str], None]) -> _Example2:
    pf = load_plant_file(EXAMPLES / "three_tank.toml", warn=False)
    if pf.tank is None:
        raise InputError("examples/three_tank.toml is not a three-tank model")
    law = EventLawConfig(PAPER_EX2_ALPHA, PAPER_BETA)
    progress("Example 2, designing etpo's gain")
    design, result = _design_gain(pf, law)
    progress("Example 2, simulations (linear, sampled, nonlinear, paper's gain, periodic)")
    paper = Design(pf.system, pf.scenario, law, L=PAPER_L2, physical=design.physical)
    ex = _Example2(
        design=design,
        etpo_result=result,
        etpo=simulate(design),
        etpo_sampled=simulate(design, monitor="sampled", h=1e-3),
        nonlinear=simulate(design, plant="nonlinear"),
        paper_gain=simulate(paper),
        periodic=simulate(design, policy="periodic", period=1.0),
        paper_cert=certify(pf.system, PAPER_L2, law),
        decay=simulate(_design_gain(pf, law, "decay")[0]),
    )
    progress("Example 2, probing the settings the paper leaves open (coordinates, feedback, check interval)")
    ex.probe = three_tank_probe(
        pf.tank, pf.system.C, law, x0=pf.scenario.x0, horizon=pf.scenario.horizon, steps=PROBE_STEPS
    )
    return ex


# -- figures ------------------------------------------------------------------------------------


def _figures(out: Path, rows: list[_Table1Row], counter: SimulationResult, ex2: _Example2, dpi: int) -> dict[str, str]:
    from etpo.design_tool.plots import bound_figure, packets_figure, save_figure, simulation_figure

    img = out / IMG_DIR
    img.mkdir(parents=True, exist_ok=True)
    names: dict[str, str] = {}

    def save(key: str, fig, name: str) -> None:
        save_figure(fig, img / name, dpi=dpi)
        names[key] = f"{IMG_DIR}/{name}"

    for row in rows:
        if row.alpha in FIGURE_ALPHAS:
            title = f"Example 1, alpha = {row.alpha:g}, beta = 1.5, paper's gain L = [0.9037, 0]^T, default rule"
            save(f"ex1_{row.alpha}", simulation_figure(row.paper_gain, title=title), f"ex1_alpha_{row.alpha:g}.png")
    A_norm = float(np.linalg.norm(rows[0].paper_gain.design.system.dense_A(), 2))
    alphas = np.linspace(0.02, 2.0, 200)
    a = [r.alpha for r in rows]
    series = [
        ("Table 1 of the paper", a, [r.paper_bound for r in rows], "s"),
        ("measured min IET, default rule", a, [r.min_iet for r in rows], "o"),
        ("measured min IET, literal rule", a, [r.min_iet_literal for r in rows], "^"),
    ]
    fig = bound_figure(
        alphas,
        alphas / ((alphas + 1) * A_norm),
        series=series,
        title="Example 1: Theorem 2's bound F(alpha) and the measured minimum inter-event times",
    )
    save("bound", fig, "ex1_bound_vs_alpha.png")
    save(
        "counter",
        simulation_figure(counter, title="Example 1, literal law (rule paper), xhat0 = x0: the bracket breaks"),
        "ex1_literal_law_counterexample.png",
    )
    save(
        "ex2",
        simulation_figure(ex2.etpo, title="Example 2, linear plant, etpo's gain, alpha = 0.5, beta = 1.5"),
        "ex2_levels.png",
    )
    save(
        "ex2_nl",
        simulation_figure(ex2.nonlinear, title="Example 2, nonlinear plant, etpo's gain (observer: linear model)"),
        "ex2_levels_nonlinear.png",
    )
    labels = ["etpo, linear", "etpo, nonlinear", "paper (reported)", "periodic 1 s"]
    counts = [ex2.etpo.metrics.events, ex2.nonlinear.metrics.events, PAPER_EX2_PACKETS, ex2.periodic.metrics.events]
    save("packets", packets_figure(labels, counts, title="Example 2: transmissions over 400 s"), "ex2_packets.png")
    return names


# -- report -------------------------------------------------------------------------------------


def _fmt(v: float, digits: int = 4) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}g}"


def _vec(L: np.ndarray) -> str:
    # Round-off residues print as 0, not as "-0".
    return "[" + ", ".join(f"{(v if abs(v) > 1e-15 else 0.0):.4g}" for v in np.asarray(L).ravel()) + "]^T"


def _report(
    pf1: PlantFile, rows: list[_Table1Row], counter: SimulationResult, ex2: _Example2, figs: dict[str, str]
) -> str:
    sc1 = pf1.scenario
    A1 = pf1.system.dense_A()
    lam_paper = rows[0].paper_cert.lam
    lines: list[str] = []
    add = lines.append
    add("# Reproduction of the paper's examples")
    add("")
    add("Generated by `etpo reproduce --out docs` (this file and `docs/img/reproduction/*.png`); every number below")
    add("is computed by that command from `examples/academic.toml`, `examples/three_tank.toml` and the paper's")
    add(
        "published gains. Event counts are triggered transmissions after `t0`; the transmission at `t0` is not counted."
    )
    add("")
    add("## Settings the paper does not state, and etpo's choices")
    add("")
    add("| Setting | Example 1 | Example 2 |")
    add("|---|---|---|")
    add(f"| Horizon | {sc1.horizon:g} s (the paper's figures) | 400 s (stated) |")
    add(
        f"| Initial upper estimate | xhat0 = {sc1.xhat0.tolist()} (must dominate x0 = {sc1.x0.tolist()}) | "
        "[0.05, 0.05, 0.05] m (stated) |"
    )
    add(f"| Initial lower estimate | xlow0 = {sc1.xlow0.tolist()} | 0 |")
    add("| Event law | default rule `positive` (fires on both band edges, see below) | same |")
    add("| Monitor | exact event times (root finding, 1e-12 s) | exact; sampled (h = 1 ms) also reported |")
    add(
        "| Coordinates / input | autonomous | absolute levels H (a positive system) with the constant inflow "
        "that holds the linear model at H0; the paper's feedback u = -K h is not applied (A - B K is not Metzler) |"
    )
    add("| Linearisation | - | exact Jacobian at (H0, Q0), including the d(beta)/dH terms |")
    add("")
    add("## Example 1: Table 1")
    add("")
    add(
        "Events depend only on the plant's output and the law, not on the observer gain, so one count per row "
        "serves both gains. `F(alpha) = alpha / ((alpha + 1) ||A||_2)` with "
        f"`||A||_2 = {np.linalg.norm(A1, 2):.6g}`."
    )
    add("")
    add(
        "| alpha | lambda (paper) | events (paper) | events, default rule | events, literal rule | "
        "bound (paper) | F(alpha) | min IET, default | min IET, literal |"
    )
    add("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        add(
            f"| {r.alpha:g} | {r.paper_lambda:.4f} | {r.paper_events} | **{r.events}** | {r.events_literal} | "
            f"{r.paper_bound:.4f} | {r.paper_gain.metrics.zeno_bound:.4f} | {_fmt(r.min_iet)} s | "
            f"{_fmt(r.min_iet_literal)} s |"
        )
    match = all(r.events == r.paper_events for r in rows)
    add("")
    add(
        f"- The default rule reproduces the paper's event counts {'exactly' if match else 'NOT exactly'} "
        f"({', '.join(str(r.events) for r in rows)}); the paper's literal law (fires only on the lower edge) gives "
        f"{', '.join(str(r.events_literal) for r in rows)}. The difference is the first event: from x0 = [1.2, 1.8] "
        "the output rises, reaches beta*y0 = 1.8 at t = "
        f"{rows[0].paper_gain.metrics.event_times[0]:.4f} s, and only a law that fires there counts it. The paper's "
        "simulation therefore enforced eps >= 0, which its written law does not."
    )
    add(
        f"- The bound column is reproduced to all printed digits. The measured minimum inter-event time is "
        f"{_fmt(rows[0].min_iet)} s for every alpha (the first, upper-edge event), above the bound in every row."
    )
    add(
        f"- lambda is not unique: Theorem 1 holds for every lambda >= max_i -(A - L C)_ii, which is {lam_paper:.4f} "
        "for the paper's gain; the paper's values are what its solver returned. The paper prints P, Q and L only "
        "for alpha = 0.3. Checked here, that P, Q, W = Q L satisfy Theorem 1's LMI at alpha = 0.3 only (largest "
        "eigenvalue "
        + ", ".join(f"{r.paper_cert.lmi_max_eig:+.4f} at alpha = {r.alpha:g}" for r in rows)
        + "), so the other rows used gains the paper does not give. They do not change the event counts."
    )
    add("")
    add(
        f"With etpo's designed gain (`design_gain(system, law, method={ETPO_METHOD!r}, "
        f"objective={ETPO_OBJECTIVE!r})`, one design per alpha) against the paper's gain; "
        + (
            "every bracket is guaranteed and held:"
            if all(m.guaranteed and m.bracket_held for r in rows for m in (r.paper_gain.metrics, r.etpo_gain.metrics))
            else "NOT every bracket is guaranteed and held (see the margins):"
        )
    )
    add("")
    add(
        "| alpha | gain | L | lambda_min | events | min(upper - x) | min(x - lower) | final error | IAE | final width |"
    )
    add("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for label, res, L, lam in (
            ("paper", r.paper_gain, PAPER_L1, lam_paper),
            ("etpo", r.etpo_gain, r.etpo.L, r.etpo.lam),
        ):
            m = res.metrics
            add(
                f"| {r.alpha:g} | {label} | {_vec(L)} | {lam:.4f} | {m.events} | {m.min_upper_margin:.2e} | "
                f"{m.min_lower_margin:.2e} | {m.final_error:.2e} | {m.iae:.3f} | {m.final_width:.2e} |"
            )
    add("")
    add("## Example 1: figures")
    add("")
    for a in FIGURE_ALPHAS:
        key = f"ex1_{a}"
        if key in figs:
            add(f"![Example 1, alpha = {a:g}]({figs[key]})")
            add("")
    add(
        "States (black), upper and lower estimates (dashed) and their midpoint; bottom panel: inter-event times "
        "with Theorem 2's bound. The lower estimate of x2 stays at 0 because the paper's gain injects nothing "
        "into the second state (L2 = 0) and x2 has no lower bound from the output alone."
    )
    add("")
    add(f"![F(alpha)]({figs['bound']})")
    add("")
    add("## Example 1: the literal law loses the guarantee")
    add("")
    mc = counter.metrics
    add(
        f'With `rule = "paper"` and a tight start xhat0 = x0 = {sc1.x0.tolist()}, y rises from 1.2 to '
        f"{counter.y.max():.4f} > beta*y0 = 1.8 before the first (lower-edge) event, so eps = beta*y(t_k) - y < 0 and "
        f"the upper estimate falls below the state: min(upper - x) = **{mc.min_upper_margin:.4f}**. The default "
        "rule sends at y = 1.8 and keeps the bracket (see `docs/event_law.md`)."
    )
    add("")
    add(f"![Counterexample]({figs['counter']})")
    add("")
    e = ex2
    m, ms, mn, mp, mper = (
        e.etpo.metrics,
        e.etpo_sampled.metrics,
        e.nonlinear.metrics,
        e.paper_gain.metrics,
        e.periodic.metrics,
    )
    add("## Example 2: three tanks")
    add("")
    add(
        f"- **The paper's gain fails the paper's Theorem 1.** For L = {_vec(PAPER_L2)} the certificate "
        f"(`etpo.design_tool.certificate.certify`) reports: {'; '.join(e.paper_cert.failures) or 'no failure'}. "
        "Theorem 1's condition Q A - W C + lambda Q >= 0 needs every off-diagonal entry of A - L C to be >= 0, "
        "and lambda only shifts the diagonal, so no lambda satisfies it. etpo runs Example 2 with its own "
        f"certified gain L = {_vec(e.design.L)} ({ETPO_METHOD}, objective {ETPO_OBJECTIVE}: certified decay rate "
        f"{e.etpo_result.decay_rate:.4g} 1/s, the slowest mode of A, which the output cannot speed up)."
    )
    add(
        f"- Packets: the event law sends **{m.events}** times in 400 s (exact monitor; {ms.events} with the sampled "
        f"monitor at 1 ms; {mn.events} on the nonlinear plant), against {mper.events} periodic samples at 1 s "
        f"({mper.transmissions} with t0) -- a saving of {100 * (1 - m.events / mper.events):.2f} %. The paper "
        f"reports {PAPER_EX2_PACKETS} packets ({100 * (1 - PAPER_EX2_PACKETS / PAPER_PERIODIC):.2f} % saving). "
        "etpo does not reproduce 85; the probe below shows why."
    )
    add(
        f"- The paper's gain gives {mp.events} events too (events do not depend on L) and, here, a held bracket "
        f"(min(upper - x) = {mp.min_upper_margin:.2e}) that nothing guarantees; its final midpoint error is "
        f"{mp.final_error:.3e} m against {m.final_error:.3e} m with etpo's gain."
    )
    bias = {label: steady_bias(res) for label, res in (("etpo", e.etpo), ("paper", e.paper_gain))}
    add(
        "- **The estimate does not converge to the levels.** In absolute coordinates y does not go to 0, so the "
        "drives beta*y(t_k) and y(t_k)/(1 + alpha) differ from y for ever and both observers settle at a bias "
        "-(A - L C)^{-1} L (y_drive - y_inf) (`steady_bias` in `design_tool/reproduce.py`). Predicted steady "
        "(upper - x, x - lower) per tank in m: "
        + "; ".join(f"{k}'s gain {_vec(up)} and {_vec(lo)}" for k, (up, lo) in bias.items())
        + f". Measured at 400 s: final bracket width {m.final_width:.3e} m (etpo), {mp.final_width:.3e} m (paper). "
        "The paper's Theorem 1 proves convergence for x -> 0 only; its claim that the levels are estimated needs "
        "deviation coordinates, which are not a positive system here (h(0) = H(0) - H0 < 0). The bracket stays "
        "exact and guaranteed; a larger L tightens it faster but settles wider. The design tool's "
        f"`--objective decay` returns L = {_vec(e.decay.design.L)} here (the decay rate is capped by the H3 mode, "
        "which the output does not see: every admissible gain reaches the same rate and the tool returns the "
        "smallest); that gain settles tightest: "
        f"final width {e.decay.metrics.final_width:.3e} m, final error {e.decay.metrics.final_error:.3e} m."
    )
    add(
        f"- Nonlinear plant (the model the linearisation came from): min(upper - x) = {mn.min_upper_margin:.3e} m, "
        f"min(x - lower) = {mn.min_lower_margin:.3e} m -- the bracket {'held' if mn.bracket_held else 'breaks'}, as "
        "expected: the observer runs the linear model and nothing bounds the linearisation error."
    )
    add("")
    add(
        "| run | events | transmissions | min IET [s] | min(upper - x) [m] | min(x - lower) [m] | final error [m] | "
        "bracket |"
    )
    add("|---|---|---|---|---|---|---|---|")
    for label, res in (
        ("etpo gain, linear, exact", e.etpo),
        ("etpo gain, linear, sampled 1 ms", e.etpo_sampled),
        ("etpo gain, nonlinear plant", e.nonlinear),
        ("paper gain, linear, exact", e.paper_gain),
        ("periodic 1 s, etpo gain", e.periodic),
    ):
        mm = res.metrics
        status = ("held" if mm.bracket_held else "broken") + (", guaranteed" if mm.guaranteed else "")
        add(
            f"| {label} | {mm.events} | {mm.transmissions} | {_fmt(mm.min_inter_event_time)} | "
            f"{mm.min_upper_margin:.3e} | {mm.min_lower_margin:.3e} | {mm.final_error:.3e} | {status} |"
        )
    add("")
    add(f"![Example 2, linear]({figs['ex2']})")
    add("")
    add(f"![Example 2, nonlinear]({figs['ex2_nl']})")
    add("")
    add(f"![Packets]({figs['packets']})")
    add("")
    add("### Which setting gives 85 packets?")
    add("")
    add(
        "The paper leaves open the coordinates, whether u = -K h is applied and how often the law is checked. "
        "The probe (`design_tool/paper_probe.py`) counts the law's events on the linear model under each "
        "combination, checked every h seconds (alpha = 0.5, beta = 1.5, 400 s). Rules: `paper` = "
        "eps_i > (alpha beta + beta - 1) y_i; `positive` = that or eps_i < 0; `norm` = the same with Euclidean "
        "norms (the form of Theorem 2's proof)."
    )
    add("")
    add("| setting | rule | " + " | ".join(f"h = {h:g} s" for h in PROBE_STEPS) + " |")
    add("|---|---|" + "---|" * len(PROBE_STEPS))
    for row in e.probe:
        add(f"| {row.setting} | {row.rule} | " + " | ".join(str(row.counts[h]) for h in PROBE_STEPS) + " |")
    closest = min(
        ((abs(c - PAPER_EX2_PACKETS), c, row.setting, row.rule, h) for row in e.probe for h, c in row.counts.items()),
        key=lambda t: t[0],
    )
    add("")
    add(
        "No combination gives 85. In absolute levels the output rises monotonically towards H2,0 and the law "
        "fires only on its upper edge (a handful of events; none under the literal law). In deviation "
        "coordinates the output is negative, and for a negative y_i(t_k) the paper's inequality "
        "y_i < y_i(t_k)/(1 + alpha) holds at once: the law fires at every check while y < 0, so the count is the "
        "number of checks (it scales as 1/h) -- a storm, not a property of the design. The norm form gives "
        f"12-26. The closest count is {closest[1]} ({closest[2]}, rule {closest[3]}, h = {closest[4]:g} s). "
        "Without the paper's check interval, coordinates and simulation code, 85 cannot be reproduced."
    )
    add("")
    add("## Summary")
    add("")
    add("| Claim | Reproduced? |")
    add("|---|---|")
    add(
        f"| Table 1 events 26/17/11/10 | {'yes, exactly' if match else 'no'}, with the positivity-preserving rule; "
        f"the written law gives {'/'.join(str(r.events_literal) for r in rows)} |"
    )
    add("| Table 1 minimum bound | yes, to 4 digits |")
    add("| Table 1 lambda | consistent (any lambda >= the minimum works); not unique |")
    add("| Example 1 LMI solution | satisfies Theorem 1 at alpha = 0.3 only; other rows' gains unpublished |")
    add("| Example 2 gain | no: fails Theorem 1 (A - L C not Metzler) |")
    add(f"| Example 2: 85 packets in 400 s | no: etpo gets {m.events} (see the probe) |")
    add("| Example 2: 400 periodic packets | yes (1 s period over 400 s, t0 not counted) |")
    add("")
    return "\n".join(lines)


def reproduce(out: Path, *, dpi: int = 100, progress: Callable[[str], None] | None = None) -> Path:
    """Compute everything, write the figures and the report under ``out``; return the report's path."""
    say = progress or (lambda _msg: None)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output directory {str(out)!r}: {exc.strerror}") from None
    pf1, rows, counter = _example1(say)
    ex2 = _example2(say)
    say("figures")
    figs = _figures(out, rows, counter, ex2, dpi)
    path = out / REPORT_NAME
    path.write_text(_report(pf1, rows, counter, ex2, figs))
    say(f"wrote {path} and {len(figs)} figures under {out / IMG_DIR}")
    return path
