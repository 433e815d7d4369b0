"""What a law's guarantee needs of the run that uses it (one note per unmet condition).

:func:`etpo.shared.sensor_core.bracket_guarantee` collects these with its own checks: a
``periodic`` law is kept only by the periodic policy, and a ``predictive`` band under a sampled
monitor only when the sensor checks on the grid the observer holds its prediction on (the declared
``sample_period``; docs/design.md, "Laws").
"""

from __future__ import annotations

from etpo.shared.laws import LawParams

__all__ = ["law_notes"]


def law_notes(law: LawParams, *, policy: str, monitor: str, h: float | None, sample_period: float) -> list[str]:
    """Reasons why the law's band is not what the run keeps (empty when it is).

    ``sample_period`` is the design's declared check period (0: none declared)."""
    kind = getattr(law, "kind", "relative")
    notes: list[str] = []
    if kind == "periodic" and policy != "periodic":
        notes.append(f"the periodic law is kept by the periodic policy, not {policy!r}")
    on_grid = h is None or abs(h - sample_period) <= 1e-9 * sample_period
    if kind == "predictive" and monitor == "sampled" and sample_period > 0 and not on_grid:
        notes.append(
            f"predictive law checked every h = {h:g} s, but the observer holds its prediction from check to check "
            f"every sample_period = {sample_period:g} s: the two grids must be the same"
        )
    return notes
