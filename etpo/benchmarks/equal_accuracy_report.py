"""What ``etpo bench accuracy`` writes: the Markdown tables and the PNG curves of its report.

The report is the dictionary of :func:`etpo.benchmarks.equal_accuracy.run_equal_accuracy` (plus the
bench's ``command``/``machine`` fields); nothing here computes a number, it only lays them out.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from etpo.benchmarks.equal_accuracy import ZOH
from etpo.design_tool.tune import FAMILIES

__all__ = ["accuracy_text", "plot_scenarios"]

_HEAD = {
    "relative": "relative",
    "absolute": "absolute (send-on-delta)",
    "mixed": "mixed",
    "predictive": "predictive",
    "periodic": "periodic",
    ZOH: "ZOH Luenberger (error, not guaranteed)",
}


def _cell(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "-"
    band = f", band {cell['input_band']:.3g}" if "input_band" in cell else ""
    return f"{cell['sends']} ({cell['param']} {cell['value']:.3g}{band})"


def _ratio(row: dict[str, Any], base: str) -> str:
    best = row["best_etpo"]
    cell = row["laws"].get(base)
    if best is None or cell is None:
        return "-"
    return f"{cell['sends'] / row['laws'][best]['sends']:.2f}x"


def plot_scenarios(report: dict[str, Any], plot_dir: Path, base: Path) -> dict[str, str]:
    """One PNG per scenario (transmissions against the accuracy level, per law); paths relative to ``base``."""
    from etpo.design_tool.plots import save_figure
    from etpo.design_tool.tune_plot import levels_figure

    plot_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for res in report["scenarios"]:
        levels = [r["level"] for r in res["rows"]]
        sends = {
            _HEAD[k]: [None if r["laws"].get(k) is None else r["laws"][k]["sends"] for r in res["rows"]]
            for k in [*FAMILIES, ZOH]
        }
        unit = f" [{res['unit']}]" if res["unit"] else ""
        fig = levels_figure(
            levels, sends, title=res["title"], xlabel=f"guaranteed accuracy level B ({res['spec']}){unit}"
        )
        path = save_figure(fig, plot_dir / f"equal_accuracy_{res['scenario']}.png")
        out[res["scenario"]] = os.path.relpath(path, base)
    return out


def accuracy_text(report: dict[str, Any]) -> str:
    """The Markdown report: per scenario a table of transmissions per law per level, then targets and bytes."""
    lines = ["# Packets at equal guaranteed accuracy", ""]
    if "command" in report:
        lines += [f"Command: `{report['command']}`" + (" (quick)" if report.get("quick") else ""), ""]
    lines += [
        "Each cell: the fewest transmissions (t0 included) meeting the level, and the law's parameter; "
        "`-`: no parameter tried met it. Every law's bracket is guaranteed; the ZOH Luenberger column is the "
        "error of a point estimate fed periodic samples, for reference only. Best etpo law: the best of "
        "relative, mixed and predictive; ratios are baseline / best etpo law.",
        "",
    ]
    heads = [_HEAD[k] for k in [*FAMILIES, ZOH]]
    for res in report["scenarios"]:
        unit = f" [{res['unit']}]" if res["unit"] else ""
        lines += [f"## {res['title']}", "", f"Accuracy: `{res['spec']}`, B = each level{unit}."]
        if res["note"]:
            lines.append(f"Note: {res['note']}.")
        if res.get("input_bands"):
            bands = ", ".join(f"{b:.3g}" for b in res["input_bands"])
            lines.append(
                f"Every law (the baselines too) is searched jointly over the held input's band {{{bands}}}{unit} "
                "(the declared band x 1, 2, 4, 8 and the input's whole range, where it is sent once); `band`: "
                "the one each cell chose."
            )
        lines.append("")
        lines.append("| level | " + " | ".join(heads) + " | best etpo | vs send-on-delta | vs periodic | violations |")
        lines.append("|---" * (len(heads) + 5) + "|")
        for r in res["rows"]:
            cells = [_cell(r["laws"].get(k)) for k in [*FAMILIES, ZOH]]
            lines.append(
                f"| {r['level']:g} | " + " | ".join(cells) + f" | {r['best_etpo'] or '-'} | {_ratio(r, 'absolute')} | "
                f"{_ratio(r, 'periodic')} | {r['violations']} |"
            )
        lines.append("")
        cov = [
            f"{k} {c['output_coverage']:.4f}"
            for r in res["rows"][:1]
            for k, c in r["laws"].items()
            if c is not None and "output_coverage" in c
        ]
        if cov:
            lines += [f"output_coverage (first level): {', '.join(cov)}", ""]
        for r in res["rows"]:
            if r.get("unmeasured"):
                span = ", ".join(f"{k} {lo:.4g}-{hi:.4g}" for k, (lo, hi) in r["unmeasured"].items())
                lines.append(f"- level {r['level']:g}: unmeasured tanks' half-widths after T/2 (best points): {span}")
        missed = [(r["level"], t) for r in res["rows"] for t in r["targets"] if t["ok"] is False]
        na = [(r["level"], t) for r in res["rows"] for t in r["targets"] if t["ok"] is None]
        passed = sum(t["ok"] is True for r in res["rows"] for t in r["targets"])
        lines.append(
            f"- targets: {passed} of {passed + len(missed)} met" + (f", {len(na)} not applicable" if na else "")
        )
        lines += [f"  - MISSED at level {lv:g}: {t['target']} ({t['detail']})" for lv, t in missed]
        lines += [f"  - not applicable at level {lv:g}: {t['target']} ({t['detail']})" for lv, t in na]
        if res["scenario"] in report.get("plots", {}):
            lines += ["", f"![{res['title']}]({report['plots'][res['scenario']]})"]
        lines.append("")
    lines += _wire_text(report.get("wire") or {})
    lines.append(
        f"Checks: {report['violations']} bracket violations over every guaranteed run, "
        f"output coverage {'1.0' if report['coverage_ok'] else 'BELOW 1.0'} on the record; "
        f"targets met {report['targets_met']} of {report['targets']}"
        + (f" ({report['targets_not_applicable']} not applicable)." if report.get("targets_not_applicable") else ".")
    )
    return "\n".join(lines)


def _wire_text(wire: dict[str, Any]) -> list[str]:
    if not wire:
        return ["Wire bytes: not measured in this run (`--quick` or `--wire off`).", ""]
    if "error" in wire:
        return [f"Wire bytes: the lab failed in this run ({wire['error']}).", ""]
    lines = ["## Bytes on the wire (one level per scenario)", "", f"Measured: {wire['wire_method']}.", ""]
    lines += ["| scenario | law | level | tuned sends | lab samples | wire bytes | bytes at tuned sends |"]
    lines += ["|---|---|---|---|---|---|---|"]
    notes: dict[str, str] = {}
    for name, s in wire["scenarios"].items():
        for r in s["sessions"]:
            if "not_in_lab" in r:
                notes[r["law"]] = r["not_in_lab"]
            lab = r.get("samples_sent", "not run (note)" if "not_in_lab" in r else "-")
            measured = r.get("wire_bytes", "-")
            priced = r.get("bytes_at_tuned_sends", r.get("estimated_wire_bytes"))
            priced_s = "-" if priced is None else f"{priced:.0f}"
            lines.append(
                f"| {name} | {r['law']} | {r['level']:g} | {r['tuned_sends']} | {lab} | {measured} | {priced_s} |"
            )
        if s.get("fit"):
            f = s["fit"]
            lines.append(
                f"| {name} | fit | | | | {f['intercept']:.0f} + {f['slope']:.1f} / sample | R2 {f['r2']:.4f} |"
            )
        if "estimated_from" in s:
            lines.append(
                f"| {name} | (estimated) | | | | {s['estimated_from']}'s intercept + "
                f"{s['overhead_per_sample']:.1f} B/sample overhead + own payload | |"
            )
    lines += [f"- {law} not run in the lab: {why}; priced by the fitted line." for law, why in notes.items()]
    return [*lines, ""]
