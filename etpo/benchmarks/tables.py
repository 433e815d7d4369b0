"""The benchmark reports as Markdown text (terminal and ``docs/benchmarks.md``); pure formatting."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["latency_text", "machine_text", "markdown_table", "packets_text", "throughput_text"]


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
