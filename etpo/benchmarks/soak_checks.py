"""The verdict of a soak run from the services' summaries, the offline references and memory; pure.

:func:`soak_verdict` reads what the sensors and observers wrote with ``--summary`` and the final
bracket of each plant run alone offline (:func:`etpo.benchmarks.soak.offline_final`), and says, check
by check, whether every plant was followed exactly once, received whole, ended, and ended where
the offline run did, and whether any process kept growing after the warm-up.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["FINAL_TOL", "soak_verdict"]

#: Largest allowed difference between a plant's final bracket in the service and offline.
FINAL_TOL = 1e-9
_LISTED = 20  # problem lists are cut to this many plant ids


def soak_verdict(
    ids: Sequence[str],
    sensor_summaries: Sequence[Mapping[str, Any]],
    observer_summaries: Sequence[Mapping[str, Any]],
    references: Sequence[tuple[Sequence[float], Sequence[float], int]],
    memory: Mapping[str, Mapping[str, float]],
    rss_growth_mb: float,
) -> dict[str, Any]:
    """Every check of a soak run, with the numbers behind it.

    Parameters
    ----------
    ids : sequence of str
        Every plant id the sensors host, in the order of ``references``.
    sensor_summaries, observer_summaries : sequence of mapping
        The ``--summary`` JSON of each sensor and observer process.
    references : sequence of (upper, lower, samples)
        Per plant of ``ids``: the final bracket and sample count of the plant run alone offline.
    memory : mapping
        Per process, at least ``growth_after_warmup_mb``.
    rss_growth_mb : float
        The allowed growth per process after the warm-up.

    Returns
    -------
    dict
        ``checks`` (name -> bool), ``problems`` (the plant ids behind each failed check, at most 20
        each), ``lost``, ``worst_final_diff`` and ``ok`` (every check passed).
    """
    sent = {pid: s for summ in sensor_summaries for pid, s in summ["plants"].items()}
    followed: dict[str, Mapping[str, Any]] = {}
    duplicates = 0
    for summ in observer_summaries:
        for pid, plant in summ["plants"].items():
            duplicates += pid in followed
            followed[pid] = plant
    missing = sorted(set(ids) - set(followed))
    bad_counts = [
        pid for pid in ids if pid in followed and followed[pid]["received"] != {"accepted": sent[pid]["samples_sent"]}
    ]
    lost = sum(int(followed[pid]["lost"]) for pid in ids if pid in followed)
    not_ended = [pid for pid in ids if pid in followed and followed[pid]["status"] != "ended"]
    worst, mismatched, count_diff = 0.0, [], []
    for pid, (up, lo, count) in zip(ids, references, strict=True):
        if count != sent[pid]["samples_sent"]:
            count_diff.append(pid)
        plant = followed.get(pid)
        if plant is None or plant["final"] is None:
            continue
        diff = max(
            float(np.max(np.abs(np.asarray(plant["final"]["upper"]) - np.asarray(up)))),
            float(np.max(np.abs(np.asarray(plant["final"]["lower"]) - np.asarray(lo)))),
        )
        worst = max(worst, diff)
        if diff > FINAL_TOL:
            mismatched.append(pid)
    grew = {
        name: m["growth_after_warmup_mb"] for name, m in memory.items() if m["growth_after_warmup_mb"] > rss_growth_mb
    }
    checks = {
        "every plant followed once": not missing and not duplicates,
        "accepted == sent for every plant": not bad_counts,
        "no sample lost": lost == 0,
        "every session ended": not not_ended,
        "sent == offline count for every plant": not count_diff,
        f"final == offline to {FINAL_TOL:g}": not mismatched,
        f"rss growth <= {rss_growth_mb:g} MB after warm-up": not grew,
        "no internal error": all(s.get("internal_errors", 0) == 0 for s in observer_summaries),
    }
    problems = {
        "missing": missing[:_LISTED],
        "duplicates": duplicates,
        "bad_counts": bad_counts[:_LISTED],
        "not_ended": not_ended[:_LISTED],
        "mismatched": mismatched[:_LISTED],
        "count_diff": count_diff[:_LISTED],
        "rss_grew": grew,
    }
    return {"checks": checks, "problems": problems, "lost": lost, "worst_final_diff": worst, "ok": all(checks.values())}
