"""What a law's guarantee needs of the run that uses it (one note per unmet condition).

:func:`etpo.shared.sensor_core.bracket_guarantee` collects these with its own checks: a
``periodic`` law is kept only by the periodic policy, and a ``predictive`` band only by a monitor
that checks the band continuously (a sampled check proves nothing of how far the prediction moves
between two checks; docs/design.md, "Laws").
"""

from __future__ import annotations

from etpo.shared.laws import LawParams

__all__ = ["law_notes"]


def law_notes(law: LawParams, *, policy: str, monitor: str) -> list[str]:
    """Reasons why the law's band is not what the run keeps (empty when it is)."""
    kind = getattr(law, "kind", "relative")
    notes: list[str] = []
    if kind == "periodic" and policy != "periodic":
        notes.append(f"the periodic law is kept by the periodic policy, not {policy!r}")
    if kind != "periodic" and policy == "event" and kind == "predictive" and monitor == "sampled":
        notes.append(
            "predictive law under a sampled monitor: the prediction's change between two checks is not bounded yet, "
            "so y may leave the band unseen"
        )
    return notes
