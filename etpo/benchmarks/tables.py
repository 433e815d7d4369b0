"""The benchmark reports as Markdown text (terminal and ``docs/benchmarks.md``); pure formatting."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = [
    "design_scaling_text",
    "latency_text",
    "machine_text",
    "markdown_table",
    "packets_text",
    "simulate_speed_text",
    "soak_text",
    "telemetry_cost_text",
    "throughput_text",
]


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table; cells are converted with ``str``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _g(v: float | None, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def machine_text(report: dict[str, Any]) -> str:
    m = report["machine"]
    load = ", ".join(f"{v:g}" for v in m["load_average"])
    return (
        f"Measured {m['date_utc']} UTC on {m['nproc']} x {m['cpu_model']} (load average {load} at the start), "
        f"Linux {m['kernel']}, Python {m['python']}, eclipse-zenoh {m['eclipse_zenoh']}, "
        f"OPENBLAS_NUM_THREADS={m['openblas_threads']}.\n\n    {report['command']}"
    )


#: Per ``wire_mode``: what the bytes are, the byte and count columns and units, what idle traffic is.
#: A relay sees TCP payload and recv() chunks, not packets: its words must not say "on the wire".
_WIRE_WORDS = {
    "netns": {
        "what": "Bytes on the wire",
        "bytes": "wire B (tx+rx)",
        "count": "wire packets",
        "unit": "packets",
        "idle": "Zenoh keep-alives and their TCP acknowledgements",
        "fit": "Wire bytes",
    },
    "loopback": {
        "what": "Bytes through the relay",
        "bytes": "relay B (tx+rx)",
        "count": "relay chunks",
        "unit": "recv() chunks",
        "idle": "Zenoh keep-alives (TCP payload only: no headers, no acknowledgements)",
        "fit": "Relay bytes",
    },
}


def packets_text(report: dict[str, Any]) -> str:
    """Per case: one row per policy, the wire fit, and the idle overhead once.

    The byte and count columns are named after ``report["wire_mode"]`` (netns when absent, as in
    reports written before the loopback relay existed).
    """
    words = _WIRE_WORDS[report.get("wire_mode", "netns")]
    out = [machine_text(report), "", f"{words['what']}: {report['wire_method']}."]
    idle = report.get("idle") or {}
    if idle:
        out.append(
            f"Idle overhead of a connected sensor that sends nothing ({idle['seconds']:g} s window): "
            f"{idle['tx_bytes_per_s']:.1f} B/s sent and {idle['rx_bytes_per_s']:.1f} B/s received "
            f"({idle['tx_packets_per_s']:.2f} + {idle['rx_packets_per_s']:.2f} {words['unit']}/s): {words['idle']}."
        )
    header = [
        "policy", "sent", "received", "payload B", words["bytes"], words["count"],
        "IAE", "max error", "IAE, ZOH", "max error, ZOH", "bracket violations", "offline IAE",
    ]  # fmt: skip
    for case in report["cases"]:
        rows = []
        for r in case["rows"]:
            a, z, w = r["accuracy"] or {}, r["zoh"] or {}, r["wire"]
            viol = "-" if not a else f"{a['violations']} / {a['points']}"
            rows.append(
                [
                    r["label"], r["samples_sent"], r["samples_received"], r["payload_bytes"], w["bytes"], w["packets"],
                    _g(a.get("iae")), _g(a.get("max_error")), _g(z.get("iae")), _g(z.get("max_error")), viol,
                    _g(r["offline"].get("iae")),
                ]
            )  # fmt: skip
        L = ", ".join(f"{v:.4g}" for v in case["L"])
        out += [
            "",
            f"### {case['title']}",
            "",
            f"Horizon {case['horizon']:g} s at speed {case['speed']:g} (plant seconds per wall second); gain "
            f"L = [{L}]^T (design {case['design_id']}); event budget {case['budget']} samples.",
            "",
            markdown_table(header, rows),
        ]
        fit = case.get("wire_fit")
        if fit:
            out.append(
                f"\n{words['fit']} = {fit['intercept']:.0f} B per session + {fit['slope']:.1f} B per sample "
                f"(least squares over the {fit['points']} sessions, R^2 = {fit['r2']:.4f})."
            )
    if report.get("pareto"):
        out.append("")
        out += [f"![Pareto, {name}]({path})" for name, path in report["pareto"].items()]
    return "\n".join(out)


def latency_text(report: dict[str, Any]) -> str:
    """Latency percentiles per path and the observer's added overhead."""
    header = ["path", "samples", "p50 [us]", "p90 [us]", "p99 [us]", "mean [us]", "max [us]"]
    rows = [
        [p["label"], p["count"], f"{p['p50']:.0f}", f"{p['p90']:.0f}", f"{p['p99']:.0f}", f"{p['mean']:.0f}",
         f"{p['max']:.0f}"]
        for p in report["paths"]
    ]  # fmt: skip
    return _one_table_text(report, header, rows, report.get("overhead_lines", []))


def throughput_text(report: dict[str, Any]) -> str:
    """Samples per second, CPU per sample and memory per number of plants and observer variant."""
    header = [
        "observer", "plants", "samples", "accepted", "samples/s", "observer CPU [us/sample]",
        "observer CPU share", "peak RSS [MB]", "RSS before load [MB]", "generator-limited", "complete",
    ]  # fmt: skip
    rows = [
        [
            r["observer"], r["plants"], r["samples"], r["accepted"], f"{r['samples_per_s']:.0f}",
            f"{r['cpu_us_per_sample']:.1f}", f"{r['cpu_share']:.2f}", f"{r['peak_rss_bytes'] / 1e6:.0f}",
            f"{r['rss_before_bytes'] / 1e6:.0f}", "yes" if r["generator_limited"] else "no",
            "yes" if r.get("complete", True) else "NO",
        ]
        for r in report["rows"]
    ]  # fmt: skip
    return _one_table_text(report, header, rows, report.get("notes", []))


def _one_table_text(
    report: dict[str, Any], header: Sequence[str], rows: Sequence[Sequence[Any]], notes: Sequence[str]
) -> str:
    """The machine paragraph, one table, then each of ``notes`` as a paragraph of its own."""
    out = [machine_text(report), "", markdown_table(header, rows)]
    out += [f"\n{line}" for line in notes]
    return "\n".join(out)


def design_scaling_text(report: dict[str, Any]) -> str:
    """One row per design (method, size, objective) and the verdict on the 5000-state LP target."""
    law = report["law"]
    header = [
        "method", "n", "objective", "seconds", "solves", "solver", "status", "certified decay [1/s]", "Hurwitz check",
    ]  # fmt: skip
    rows = []
    for r in report["rows"]:
        head = [r["method"], r["n"], r["objective"], f"{r['seconds']:.2f}"]
        if "error" in r:
            rows.append([*head, "-", f"FAILED: {r['error']}", "-", "-", "-"])
            continue
        check = r["hurwitz"] if r["ok"] else f"FAILED ({r['hurwitz']})"
        rows.append([*head, r["solves"], r["solver"], r["status"], f"{r['decay']:.4f}", check])
    notes = [f"alpha = {law['alpha']:g}, beta = {law['beta']:g}."]
    t = report["target"]
    if t is not None:
        verdict = "met" if t["met"] else "MISSED"
        notes.append(
            f"Target: lp n={t['n']} feasible design in {t['seconds']:.2f} s (< {t['limit_seconds']:g} s): {verdict}."
        )
    return _one_table_text(report, header, rows, notes)


def simulate_speed_text(report: dict[str, Any]) -> str:
    """Per case: events, the first run, the median and the fastest of the repeats, against the target."""
    header = ["case", "events", "first run [s]", "median [s]", "min [s]", f"under {report['target_s']:g} s"]
    rows = [
        [r["case"], r["events"], f"{r['first_s']:.3f}", f"{r['median_s']:.3f}", f"{r['min_s']:.3f}",
         "yes" if r["met"] else "MISSED"]
        for r in report["rows"]
    ]  # fmt: skip
    notes = [f"Timed runs per case after the first: {report['repeat']}; slowest: {report['slowest_s']:.3f} s."]
    return _one_table_text(report, header, rows, notes)


def telemetry_cost_text(report: dict[str, Any]) -> str:
    """Per role: time spent in the telemetry calls, time until on disk, throughput, file size, drops."""
    header = [
        "role", "series x rows", "calls", "caller [ms]", "per call [us]", "on disk after [s]", "M values/s",
        "file [MiB]", "dropped",
    ]  # fmt: skip
    n = report["rows_logged"]
    rows = [
        [r["role"], f"{r['series']} x {n}", r["calls"], f"{r['caller_s'] * 1e3:.1f}", f"{r['us_per_call']:.1f}",
         f"{r['on_disk_s']:.2f}", f"{r['values_per_s'] / 1e6:.2f}", f"{r['file_bytes'] / 2**20:.1f}", r["dropped"]]
        for r in report["roles"]
    ]  # fmt: skip
    events = sum(r["events"] for r in report["roles"])
    notes = [
        f"Telemetry cost, {report['horizon']:g} s at h = {report['h']:g} s ({n} rows), {report['chunk']} rows per "
        f"call, {events} events (one per {report['event_every']:g} s); save mode to a local .rrd file."
    ]
    return _one_table_text(report, header, rows, notes)


def soak_text(report: dict[str, Any]) -> str:
    """The soak's totals, memory per process and each check (the lines of docs/results/soak-*.txt)."""
    r, c = report, report["config"]
    spp = r["samples_per_plant"]
    lines = [
        f"soak: {c['plants']} plants x {c['horizon']:g} s plant time at speed {c['speed']:g}, {c['sensors']} sensor "
        f"and {c['observers']} observer process(es), one router; run {r['run_wall_s']} s wall",
        f"  samples sent     {r['samples_sent']} ({spp['min']}-{spp['max']} per plant, mean {spp['mean']}); "
        f"periodic 1 s baseline {r['periodic_equivalent_1s']}; {r['payload_bytes']} payload bytes",
        f"  estimates        {r['estimates_published']} published; sensor max lag {r['sensor_max_lag_s']:.3f} s",
        f"  lost             {r['lost']}; worst |final - offline| {r['worst_final_diff']:.1e}",
    ]
    for name, m in r["memory"].items():
        lines.append(
            f"  {name:<15s}  rss {m['rss_start_mb']:.1f} -> {m['rss_after_warmup_mb']:.1f} (warm) -> "
            f"{m['rss_end_mb']:.1f} MB (max {m['rss_max_mb']:.1f}, growth {m['growth_after_warmup_mb']:+.1f}), "
            f"cpu {m['cpu_s']:.1f} s"
        )
    lines += [f"  [{'ok' if passed else 'FAIL'}] {name}" for name, passed in r["checks"].items()]
    return machine_text(report) + "\n\n" + "\n".join(f"    {line}" for line in lines)
