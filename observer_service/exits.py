"""Exit codes of ``etpo observer --until-end``: what a supervisor learns from how the run ended.

An observer run with ``--until-end`` finishes by itself; its exit code must say whether the stream it
followed was complete. It is 0 only when every plant's session ended (END, or STOP for a sensor
stopped early) with every sample up to the announced last one applied and nothing contradicting that
end; otherwise the code names what went wrong, the worst plant deciding (docs/deploy.md has the table).
Pure: it reads the plants' summaries (:meth:`~etpo.observer_service.state.PlantState.summary`).
"""

from __future__ import annotations

from typing import Any

from etpo.shared.errors import EtpoError
from etpo.shared.shutdown import EXIT_STUCK

__all__ = [
    "CONFLICTED",
    "EXIT_BAD_INPUT",
    "EXIT_INCOMPLETE",
    "EXIT_OK",
    "EXIT_STALE",
    "EXIT_STUCK",
    "WITHDRAWN",
    "until_end_exit",
]

EXIT_OK = 0
#: A flag or file was refused (one line on stderr).
EXIT_BAD_INPUT = EtpoError.exit_code
#: A session ended, but not every sample was applied (lost ones), or its end was contradicted and the
#: final estimate withdrawn, or it met a conflict (a forged or replayed message).
EXIT_INCOMPLETE = 4
#: A plant's sensor vanished without its END and did not come back within ``--grace``.
EXIT_STALE = 5
#: Prefix of the ``not_guaranteed_because`` entry of a plant whose published final estimate was withdrawn.
WITHDRAWN = "withdrawn"
#: Prefix of the ``not_guaranteed_because`` entry of a session that met a conflict (a forged or second
#: sensor: docs/protocol.md, "Conflicts"); such a session's END does not end the run with 0.
CONFLICTED = "conflict"


def _plant_exit(p: dict[str, Any]) -> tuple[int, str | None]:
    """The exit code one plant's summary calls for, and why (``None`` for 0)."""
    if not p["ended"]:
        if p["sensor_alive"] is False:
            return EXIT_STALE, f"sensor gone past the grace without its END ({p['applied']} sample(s) applied)"
        return EXIT_STALE, f"session not over ({p['status']}, {p['applied']} sample(s) applied)"
    contradicted = [w for w in p["not_guaranteed_because"] if w.startswith((WITHDRAWN, f"{CONFLICTED}:"))]
    if contradicted:
        return EXIT_INCOMPLETE, contradicted[0]
    if p["lost"]:
        return EXIT_INCOMPLETE, f"ended with {p['lost']} sample(s) lost ({p['applied']} applied)"
    return EXIT_OK, None


def until_end_exit(plants: dict[str, dict[str, Any]]) -> tuple[int, list[str]]:
    """The exit code of a run that ended by itself with ``--until-end``, and one reason per plant
    that is not 0 (``"<plant>: <why>"``). The largest code wins: stale over incomplete over 0."""
    code, why = EXIT_OK, []
    for pid, p in sorted(plants.items()):
        c, reason = _plant_exit(p)
        if reason is not None:
            why.append(f"{pid}: {reason}")
        code = max(code, c)
    return code, why
