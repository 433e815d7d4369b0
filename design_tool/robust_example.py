"""The three tanks as a plant people have: nonlinear, with inflow steps and a bounded disturbance.

The interval model of ``examples/three_tank_interval.toml`` (Torricelli outflows sector-bounded on
the declared level range, issue 15) with a disturbance bound ``|w| <= 2e-5 m/s`` on every tank and
the inflow stepped +15 % at 100 s and to -10 % at 250 s. The accuracy benchmark and
``etpo demo --example three-tank-robust`` run it with the nonlinear (Torricelli) plant.
"""

from __future__ import annotations

import tomllib

import numpy as np

from etpo.shared.design_file import Design, EventLawConfig
from etpo.shared.plant_file import InputSchedule

__all__ = ["W_BOUND", "robust_three_tanks"]

#: The declared disturbance bound on every tank's level rate [m/s].
W_BOUND = 2e-5


def robust_three_tanks(law: EventLawConfig | None = None) -> Design:
    """The robust three-tank design (gain from the interval LP/LMI, certified) with its inflow steps."""
    from etpo.design_tool.design import design_for_plant, make_design
    from etpo.resources import example_plant
    from etpo.shared.plant_file import parse_plant

    path = example_plant("three_tank_interval.toml")
    raw = tomllib.loads(path.read_text())
    raw["uncertainty"].update(w_lo=[-W_BOUND] * 3, w_hi=[W_BOUND] * 3)
    pf = parse_plant(raw, str(path), warn=False)
    law = EventLawConfig(0.1, 1.1) if law is None else law
    d = make_design(pf, law, design_for_plant(pf, law))
    q0 = float(d.scenario.input.at(0.0)[0])
    steps = InputSchedule(np.array([0.0, 100.0, 250.0]), np.array([[q0], [1.15 * q0], [0.9 * q0]]))
    sc = d.scenario
    return d.with_scenario(type(sc)(sc.x0, sc.xhat0, sc.xlow0, sc.horizon, steps))
