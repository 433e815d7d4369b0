"""The benchmark cases (the paper's two examples) and the sampling policies compared on them.

Every policy of a case uses the same plant, initial state, initial estimates ``xhat0, xlow0`` and
observer gain ``L``; only when the sensor transmits changes. The gain is etpo's certified design
for the case's ``alpha`` (``design_gain(..., method="lmi", objective="feasible")``): the paper gives
a gain for Example 1 at ``alpha = 0.3`` only, and its Example 2 gain fails Theorem 1
(``docs/paper_reproduction.md``).

Policies (:func:`policy_runs`), with ``N`` the number of transmissions of the event law (``t0``
included):

``event``            the event law, etpo's default rule (both band edges)
``event-literal``    the paper's literal law (lower edge only): a design of its own (another design id)
``periodic-1s``      every 1 s, the paper's baseline
``periodic-0.1s``    every 0.1 s
``periodic-budget``  periodic with ``N`` transmissions: period ``T / (N - 1)``
``deadband-budget``  send-on-delta ``|y - y(t_k)| > d`` with ``d`` tuned to ``N`` transmissions
"""

from __future__ import annotations

from dataclasses import dataclass

from etpo.design_tool.design import design_gain, make_design
from etpo.resources import example_plant
from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.plant_file import load_plant_file

__all__ = [
    "BETA",
    "EXAMPLE1_ALPHAS",
    "EXAMPLE2_ALPHA",
    "Case",
    "PolicyRun",
    "make_case",
    "make_cases",
    "policy_runs",
]

EXAMPLES_DIR = example_plant("academic.toml").parent
#: The paper's beta (both examples) and the alphas of its Table 1 and of Example 2.
BETA = 1.5
EXAMPLE1_ALPHAS = (0.3, 0.5, 0.9, 1.0)
EXAMPLE2_ALPHA = 0.5
_PLANT_FILES = {"academic": "academic.toml", "three_tank": "three_tank.toml"}
_TITLES = {"academic": "Example 1", "three_tank": "Example 2 (three tanks)"}


@dataclass(frozen=True, eq=False)
class Case:
    """One example at one ``alpha`` with its certified design (default rule).

    Attributes
    ----------
    name : str
        Short id, also the prefix of the plant ids of its runs (``ex1-a0.3``, ``tank-a0.5``).
    example : str
        ``"academic"`` or ``"three_tank"``.
    design : Design
        Default rule; :attr:`literal` is the same design under the paper's literal rule.
    """

    name: str
    example: str
    design: Design

    @property
    def title(self) -> str:
        return f"{_TITLES[self.example]}, alpha = {self.design.law.alpha:g}"

    @property
    def literal(self) -> Design:
        return self.design.with_law(rule="paper")

    @property
    def horizon(self) -> float:
        return float(self.design.scenario.horizon)


@dataclass(frozen=True)
class PolicyRun:
    """One sensor configuration of a case.

    Attributes
    ----------
    tag : str
        Id of the run inside its case (``event``, ``periodic-1s`` ...).
    label : str
        Human-readable name for tables and plots.
    policy : {"event", "periodic", "deadband"}
    period, deadband : float
        Parameters of the periodic and deadband policies.
    rule : {"positive", "paper"}
        Which design the sensor and observer load (the literal law is another design).
    """

    tag: str
    label: str
    policy: str
    period: float = 1.0
    deadband: float = 0.0
    rule: str = "positive"


def make_case(example: str, alpha: float) -> Case:
    """The case ``example`` at ``alpha`` with etpo's certified gain for that law."""
    pf = load_plant_file(EXAMPLES_DIR / _PLANT_FILES[example], warn=False)
    law = EventLawConfig(alpha, BETA)
    design = make_design(pf, law, design_gain(pf.system, law, method="lmi", objective="feasible"))
    prefix = "ex1" if example == "academic" else "tank"
    return Case(f"{prefix}-a{alpha:g}", example, design)


def make_cases(quick: bool) -> list[Case]:
    """Example 1 at every alpha of Table 1 (only 0.3 with ``quick``) and Example 2 at alpha 0.5."""
    alphas = EXAMPLE1_ALPHAS[:1] if quick else EXAMPLE1_ALPHAS
    return [*(make_case("academic", a) for a in alphas), make_case("three_tank", EXAMPLE2_ALPHA)]


def policy_runs(budget_period: float, deadband: float) -> list[PolicyRun]:
    """The six runs of a case, given the equal-budget period and the tuned deadband."""
    return [
        PolicyRun("event", "event, etpo rule", "event"),
        PolicyRun("event-literal", "event, paper's literal rule", "event", rule="paper"),
        PolicyRun("periodic-1s", "periodic 1 s", "periodic", period=1.0),
        PolicyRun("periodic-0.1s", "periodic 0.1 s", "periodic", period=0.1),
        PolicyRun("periodic-budget", f"periodic {budget_period:.4g} s (equal budget)", "periodic", budget_period),
        PolicyRun("deadband-budget", f"send-on-delta {deadband:.4g} (equal budget)", "deadband", deadband=deadband),
    ]
