"""The report of ``etpo demo``: one dict of numbers (``--json``) and its text form (pure, no I/O).

:func:`build_report` reads the two services' summaries and the estimates the demo heard, and
checks ``lower <= x(t) <= upper`` against the true state recomputed from the same design;
:func:`format_report` renders the dict as the lines the demo prints. :data:`REPORT_KEYS` are the
keys of the JSON object, which stay stable.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etpo.shared.design_file import Design
from etpo.shared.observer import bracket_tolerance
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateMessage

__all__ = ["REPORT_KEYS", "RUN_KEYS", "bracket_check", "build_report", "format_report", "latest_per_time"]

#: Keys of the report, in this order (``etpo demo --json`` prints them all; absent values are null).
REPORT_KEYS = (
    "example",
    "design_id",
    "law",
    "alpha",
    "beta",
    "horizon",
    "speed",
    "samples_sent",
    "samples_received",
    "payload_bytes",
    "bytes_per_sample",
    "status_messages",
    "status_bytes",
    "accuracy",
    "accuracy_reached",
    "accuracy_met",
    "baseline_accuracy",
    "periodic_equivalent",
    "period",
    "periodic_bytes",
    "saving_percent",
    "byte_saving_percent",
    "paper_law_samples",
    "paper_law_accuracy",
    "paper_law_met",
    "estimation_error",
    "relative_error",
    "bracket_held",
    "bracket_min_margin",
    "estimate_times",
    "overtaken",
    "observer_status",
    "not_guaranteed_because",
    "ok",
)
#: Keys ``etpo demo`` adds after the run: the merged recording, the plot, the viewer it started
#: (``{mode, url, pid, kept}``), the warning lines the services wrote, wall seconds, the run directory.
RUN_KEYS = ("router", "recording", "plot", "viewer", "warnings", "wall_seconds", "run_dir")


def latest_per_time(estimates: list[EstimateMessage]) -> list[EstimateMessage]:
    """The last estimate published for each plant time, sorted by time.

    A real-time estimate that a late sample overtook is published again, corrected (see
    :mod:`etpo.observer_service.state`): the later one counts.
    """
    latest = {m.t: m for m in estimates}
    return [latest[t] for t in sorted(latest)]


def bracket_check(design: Design, estimates: list[EstimateMessage], plant: str = "linear") -> tuple[bool, float, int]:
    """``(held, min margin, count)`` of ``lower <= x(t) <= upper`` over the estimates (last per time),
    against the true state of the ``plant`` the sensor ran."""
    latest = latest_per_time(estimates)
    if not latest:
        return False, math.nan, 0
    truth = SampleSource(design, plant=plant)
    worst = math.inf
    held = True
    for m in latest:
        x = truth.state_at(min(m.t, truth.horizon))
        tol = float(bracket_tolerance(x))
        margin = float(min(np.min(m.upper - x), np.min(x - m.lower)))
        worst = min(worst, margin)
        held = held and margin >= -tol
    return held, worst, len(latest)


def build_report(
    design: Design,
    example: str,
    speed: float,
    sensor: dict[str, Any],
    observer: dict[str, Any],
    estimates: list[EstimateMessage],
    comparison: dict[str, Any] | None = None,
    *,
    simulated: str = "linear",
) -> dict[str, Any]:
    """The demo's numbers from the sensor's and the observer's ``--summary`` files and the estimates.

    ``comparison`` holds the equal-accuracy keys (:func:`etpo.demo_baseline.compare`): the
    periodic baseline that guarantees the same accuracy, and the paper's law; without it the
    periodic baseline is the sensor's (one sample per second, whatever accuracy that gives).
    ``simulated`` is the plant the sensor ran (``linear`` or ``nonlinear``): the true state's.
    ``ok`` is true when the counts are equal, the observer saw the session end with a final
    estimate, and the bracket held at every estimate time.
    """
    plant = observer["plants"].get(sensor["plant_id"], {})
    sent = int(sensor["samples_sent"])
    received = int(plant.get("received", {}).get("accepted", 0))
    final = plant.get("final")
    held, margin, count = bracket_check(design, estimates, simulated)
    err = rel = None
    if final is not None:
        x_T = np.array(sensor["final_state"], dtype=float)
        err = float(np.linalg.norm(np.array(final["midpoint"], dtype=float) - x_T))
        rel = err / max(float(np.linalg.norm(x_T)), 1e-300)
    reasons = [r for r in plant.get("not_guaranteed_because", []) if r != "sensor not certified"]
    report: dict[str, Any] = {
        "example": example,
        "design_id": design.design_id,
        "law": law_text(design),
        "alpha": float(design.law.alpha),
        "beta": float(design.law.beta),
        "horizon": float(sensor["horizon"]),
        "speed": float(speed),
        "samples_sent": sent,
        "samples_received": received,
        "payload_bytes": int(sensor["payload_bytes"]),
        "bytes_per_sample": float(sensor["bytes_per_sample"]),
        "status_messages": int(sensor["status_messages"]),
        "status_bytes": int(sensor["status_bytes"]),
        **_baseline(sensor, comparison),
        "estimation_error": err,
        "relative_error": rel,
        "bracket_held": held,
        "bracket_min_margin": margin if math.isfinite(margin) else None,
        "estimate_times": count,
        "overtaken": int(plant.get("overtaken", 0)),
        "observer_status": plant.get("status", "none"),
        "not_guaranteed_because": [*sensor.get("not_certified_because", []), *reasons],
        "ok": bool(sent == received and final is not None and plant.get("ended", False) and held),
    }
    return {k: report[k] for k in REPORT_KEYS}


def law_text(design: Design) -> str:
    """The design's event law in a few words (``relative alpha 0.3, beta 1.5``, ``predictive delta 0.0037``)."""
    law = design.law
    if law.kind == "relative":
        return f"relative alpha {law.alpha:g}, beta {law.beta:g} (the paper's)"
    if law.kind == "periodic":
        return f"periodic, every {law.period:g} s"
    if law.kind == "mixed":
        return f"mixed delta {law.abs_threshold:.4g}, rel {law.rel:g}"
    if law.kind == "predictive":
        return f"predictive ({law.predictor} predictor) delta {law.abs_threshold:.4g}"
    return f"{law.kind} delta {law.abs_threshold:.4g}"


def _baseline(sensor: dict[str, Any], comparison: dict[str, Any] | None) -> dict[str, Any]:
    """The periodic baseline and the savings: at the same guaranteed accuracy (``comparison``), or the sensor's."""
    sent = int(sensor["samples_sent"])
    c = dict.fromkeys(("accuracy", "accuracy_reached", "accuracy_met", "baseline_accuracy", "paper_law_samples",
                       "paper_law_accuracy", "paper_law_met"))  # fmt: skip
    if comparison is None:
        c.update(periodic_equivalent=int(sensor["periodic_equivalent"]), period=float(sensor["period"]))
    else:
        c.update(comparison)
    periodic = c["periodic_equivalent"]
    status = int(sensor["status_bytes"]) / max(int(sensor["status_messages"]), 1)
    # A periodic sensor sends its samples, START and END (no attestations: its silence proves nothing).
    c["periodic_bytes"] = None if periodic is None else round(periodic * float(sensor["bytes_per_sample"]) + 2 * status)
    ours = int(sensor["payload_bytes"]) + int(sensor["status_bytes"])
    c["saving_percent"] = None if not periodic else 100.0 * (1.0 - sent / periodic)
    c["byte_saving_percent"] = None if not c["periodic_bytes"] else 100.0 * (1.0 - ours / c["periodic_bytes"])
    return c


def format_report(r: dict[str, Any]) -> str:
    """The report as the demo prints it (one header line, then aligned ``name  value`` lines)."""
    equal = "equal" if r["samples_sent"] == r["samples_received"] else "DIFFERENT"
    lines = [
        f"etpo demo: {r['example']} (design {r['design_id']}, law {r['law']}), "
        f"horizon {r['horizon']:g} s at speed {r['speed']:g}",
        f"  samples sent / received   {r['samples_sent']} / {r['samples_received']}  ({equal})",
        f"  payload bytes             {r['payload_bytes']} ({r['bytes_per_sample']:.1f} per sample); "
        f"{r['status_messages']} status messages, {r['status_bytes']} bytes",
    ]
    if r["accuracy"] is not None:
        met = "met" if r["accuracy_met"] else "NOT met"
        lines += [
            f"  accuracy asked            {r['accuracy']} (guaranteed half-width of the bracket)",
            f"  accuracy reached          {r['accuracy_reached']} ({met}; from the published estimates)",
        ]
    same = "" if r["accuracy"] is None else f" for the same guaranteed accuracy ({r['baseline_accuracy']})"
    if r["periodic_equivalent"] is None:
        lines.append(f"  periodic baseline         no period tried guarantees it{same}")
    else:
        lines += [
            f"  periodic baseline         {r['periodic_equivalent']} samples (one every {r['period']:g} s), "
            f"{r['periodic_bytes']} bytes{same}",
            f"  saving                    {r['saving_percent']:.1f} % of the samples, "
            f"{r['byte_saving_percent']:.1f} % of the bytes (status and attestations included)",
        ]
    if r["paper_law_samples"] is not None:
        verdict = "meets it" if r["paper_law_met"] else "does not meet it"
        lines.append(
            f"  the paper's law           {r['paper_law_samples']} samples, reaches {r['paper_law_accuracy']} "
            f"({verdict}; simulated on the same scenario)"
        )
    if r["estimation_error"] is not None:
        lines.append(
            f"  estimation error at T     |midpoint - x| = {r['estimation_error']:.3e} "
            f"(relative {r['relative_error']:.3e})"
        )
    margin = math.nan if r["bracket_min_margin"] is None else r["bracket_min_margin"]
    lines.append(
        f"  lower <= x <= upper       {'held' if r['bracket_held'] else 'BROKEN'} at all {r['estimate_times']} "
        f"estimate times (min margin {margin:.3e}; {r['overtaken']} late samples made the grid re-publish)"
    )
    why = "; ".join(r["not_guaranteed_because"])
    lines.append(f"  observer status           {r['observer_status']}" + (f" (not guaranteed: {why})" if why else ""))
    return "\n".join(lines)
