"""Gain design for event-based positive observers: ``etpo design``, ``etpo check``, ``etpo sweep``.

The pure math lives in :mod:`etpo.design_tool.structure` (admissible gain entries),
:mod:`etpo.design_tool.certificate` (the independent numpy check), :mod:`etpo.design_tool.lyapunov`
(closed-form diagonal Lyapunov matrices), :mod:`etpo.design_tool.lmi` (Theorem 1, cvxpy),
:mod:`etpo.design_tool.lp` (copositive LP, HiGHS), :mod:`etpo.design_tool.steps` (one solver call's result)
and :mod:`etpo.design_tool.design` (solve, polish, certify, maximise decay). The commands are
``cli_design``, ``cli_check`` and ``cli_sweep`` with helpers in ``cli_common``; see
``docs/design.md``. Import the submodules directly: this package imports nothing heavy itself.
"""

__all__: list[str] = []
