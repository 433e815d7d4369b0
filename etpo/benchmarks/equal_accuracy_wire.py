"""Wire bytes at equal guaranteed accuracy, measured through ``etpo bench packets``'s lab.

The best design of every law at one accuracy level per simulated scenario runs as a real sensor
session through :func:`etpo.benchmarks.packets.run_packets` (network namespaces, or the loopback
relay without root); a line ``bytes = a + b samples`` is fitted per scenario over its sessions. The
lab's sensor simulates the *linear* plant, so for the three tanks (whose tuned counts come from the
nonlinear plant) the table prices the tuned count with that line. The record cannot be replayed by
the lab's sensor: its bytes are the three tanks' fitted intercept and per-sample overhead (slope
minus the mean payload per sample) plus the exact payload of the record's own samples, encoded
with :func:`etpo.shared.wire.encode_sample` (they carry the input too). A law the lab's sensor
cannot run (:data:`LAB_SKIP`, with the reason) is priced by its scenario's line as well.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from etpo.benchmarks.equal_accuracy import AccuracyScenario
from etpo.design_tool.tune import FAMILIES, law_design
from etpo.processes import ChildError

__all__ = ["LAB_SKIP", "WALL", "measure_wire"]

#: Wall seconds per sensor session.
WALL = 2.0
#: Laws the lab's sensor service cannot run, and why: priced by the scenario's fitted line (a sample's
#: encoding does not depend on the law). Empty: since the live sensor runs every law (the predictive
#: law's band from its replica, sensor_service/sent_band.py), every law is measured on the wire.
LAB_SKIP: dict[str, str] = {}


def measure_wire(
    scenarios: list[AccuracyScenario],
    results: list[dict[str, Any]],
    *,
    wire: str,
    progress: Callable[[str], None],
    row_index: int = 1,
) -> dict[str, Any]:
    """Wire bytes of each law's best design at one level per scenario, through the packet lab (module docstring)."""
    from etpo.benchmarks import packets
    from etpo.benchmarks.budget import DeadbandTuning
    from etpo.benchmarks.cases import Case, PolicyRun
    from etpo.benchmarks.stats import fit_line

    plans, where = [], []
    skipped: dict[str, list[tuple[str, float, int]]] = {}
    for scn, res in zip(scenarios, results, strict=True):
        if scn.example is None or not res["rows"]:
            continue
        k_wire = min(row_index, len(res["rows"]) - 1)
        order = [k_wire, *(k for k in range(len(res["rows"])) if k != k_wire)]  # the wire level's laws first
        for k in order:
            row = res["rows"][k]
            # Every law at the wire level; the periodic law at the other levels too (more points for the line).
            for kind in FAMILIES if k == k_wire else ("periodic",):
                cell = row["laws"].get(kind)
                if cell is None:
                    continue
                if kind in LAB_SKIP:
                    skipped.setdefault(scn.name, []).append((kind, row["level"], cell["sends"]))
                    continue
                d = law_design(scn.design, kind, cell["value"], input_band=cell.get("input_band"))
                case = Case(f"acc-{scn.name}-{kind}-{k}", scn.example, d)
                run = PolicyRun("tuned", f"{kind} {cell['param']} {cell['value']:.4g}", "event")
                tuning = DeadbandTuning(0.0, 0, 0, 0, (0.0, 0.0))  # no deadband baseline in these plans
                plans.append(packets.CasePlan(case, cell["sends"], tuning, (run,)))
                where.append((scn.name, kind, row["level"], cell["sends"]))
    if not plans:
        return {}
    settings = packets.PacketSettings(wall=WALL, idle_seconds=1.0, wire=wire)
    try:
        lab = packets.run_packets(plans, settings, progress=progress)
    except ChildError as exc:  # the offline tables stand; the report says why there are no bytes
        progress(f"the lab failed, no wire bytes in this run: {exc}")
        return {"error": str(exc)}
    sessions: dict[str, list[dict[str, Any]]] = {}
    for (name, kind, level, tuned), case in zip(where, lab["cases"], strict=True):
        r = case["rows"][0]
        sessions.setdefault(name, []).append(
            {
                "law": kind,
                "level": level,
                "tuned_sends": tuned,
                "offline_sends": r["offline"]["transmissions"],
                "samples_sent": r["samples_sent"],
                "samples_received": r["samples_received"],
                "payload_bytes": r["payload_bytes"],
                "wire_bytes": r["wire"]["bytes"],
                "violations": None if r["accuracy"] is None else r["accuracy"]["violations"],
            }
        )
    every = [r for rows in sessions.values() for r in rows]
    pooled = fit_line([r["samples_sent"] for r in every], [r["wire_bytes"] for r in every])
    out: dict[str, Any] = {
        "wire_mode": lab["wire_mode"],
        "wire_method": lab["wire_method"],
        "pooled_fit": None if pooled is None else pooled.to_dict(),
        "scenarios": {},
    }
    for name, rows in sessions.items():
        own = fit_line([r["samples_sent"] for r in rows], [r["wire_bytes"] for r in rows])
        fit = own or pooled  # one session (or one count) only: the line through every session of the run
        payload = float(np.mean([r["payload_bytes"] / max(r["samples_sent"], 1) for r in rows]))
        for kind, level, tuned in skipped.get(name, []):
            rows.append({"law": kind, "level": level, "tuned_sends": tuned, "not_in_lab": LAB_SKIP[kind]})
        for r in rows:  # the tuned run's sends (nonlinear plant for the tanks) priced by the fitted line
            r["bytes_at_tuned_sends"] = None if fit is None else fit.intercept + fit.slope * r["tuned_sends"]
        out["scenarios"][name] = {
            "fit": None if fit is None else fit.to_dict(),
            "fit_over": "this scenario's sessions" if own is not None else "every session of the run",
            "payload_per_sample": payload,
            "sessions": rows,
        }
    tanks = out["scenarios"].get("three_tanks")
    for scn, res in zip(scenarios, results, strict=True):
        if scn.name.startswith("record") and res["rows"] and tanks is not None and tanks["fit"] is not None:
            row = res["rows"][min(row_index, len(res["rows"]) - 1)]
            out["scenarios"][scn.name] = _record_estimate(scn, row, tanks)
    return out


def _record_estimate(scn: AccuracyScenario, row: dict[str, Any], tanks: dict[str, Any]) -> dict[str, Any]:
    """The record's bytes per law: the three tanks' intercept and per-sample overhead, plus its own payload."""
    from etpo.design_tool.tune import Recorded
    from etpo.shared.wire import encode_sample

    r = scn.runner
    assert isinstance(r, Recorded)
    fit = tanks["fit"]
    over = fit["slope"] - tanks["payload_per_sample"]  # framing/TCP bytes per sample beyond the payload
    est = []
    for kind in FAMILIES:
        cell = row["laws"].get(kind)
        if cell is None:
            continue
        d = law_design(scn.design, kind, cell["value"], input_band=cell.get("input_band"))
        rep = r.replay(d)
        payload = sum(len(encode_sample(d.design_id, 1, ev)) for ev in rep.events)
        est.append(
            {
                "law": kind,
                "level": row["level"],
                "tuned_sends": cell["sends"],
                "payload_bytes": payload,
                "estimated_wire_bytes": fit["intercept"] + len(rep.events) * over + payload,
            }
        )
    return {"estimated_from": "three_tanks", "overhead_per_sample": over, "sessions": est}
