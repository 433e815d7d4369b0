"""``etpo bench accuracy --quick``: the counts, not the timings.

One quick run (offline, no lab) per module; its cells are re-run independently here (a reported
count must be what simulate/replay gives for the reported parameter), the checks must be what the
counts imply, and the target logic must flag a missed target (made-up rows where it must fail).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from etpo.benchmarks import equal_accuracy
from etpo.benchmarks.equal_accuracy import BASELINES, ETPO_LAWS, ZOH, _targets
from etpo.cli import main
from etpo.design_tool.tune import FAMILIES, law_design


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("acc")
    report = out / "r.md"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["bench", "accuracy", "--quick", "--json", "--plot-dir", str(out), "--report", str(report)])
    assert rc == 0
    return json.loads(buf.getvalue()), out


def test_quick_runs_every_scenario_at_one_level_with_zero_violations(quick: tuple[dict[str, Any], Path]) -> None:
    rep, out = quick
    assert [s["scenario"] for s in rep["scenarios"]] == ["example1", "three_tanks", "record"]
    assert rep["violations"] == 0 and rep["coverage_ok"] and rep["ok"] and rep["wire"] == {}
    for s in rep["scenarios"]:
        assert len(s["rows"]) == 1
        row = s["rows"][0]
        assert set(row["laws"]) == {*FAMILIES, ZOH} and row["violations"] == 0
        met = {k: v for k, v in row["laws"].items() if v is not None}
        assert "periodic" in met  # the densest periodic law meets every quick level
        assert all(v["sends"] >= 1 and v["violations"] == 0 for v in met.values())
        assert all(v["verified"] for k, v in met.items() if k != ZOH)
        band = [(row["laws"][k]["sends"], k) for k in ETPO_LAWS if row["laws"][k] is not None]
        assert row["best_etpo"] == (min(band)[1] if band else None)
        assert (out / f"equal_accuracy_{s['scenario']}.png").stat().st_size > 10_000
    record = rep["scenarios"][2]["rows"][0]["laws"]
    assert all(c["output_coverage"] == 1.0 for k, c in record.items() if c is not None and k != ZOH)
    text = (out / "r.md").read_text()
    assert text.startswith("# Packets at equal guaranteed accuracy") and "| level | relative |" in text


def test_reported_counts_are_what_an_independent_run_gives(quick: tuple[dict[str, Any], Path]) -> None:
    from etpo.design_tool.simulation import simulate

    rep, _ = quick
    ex1 = equal_accuracy._example1()
    row = rep["scenarios"][0]["rows"][0]
    for kind in FAMILIES:
        cell = row["laws"][kind]
        if cell is None:
            continue
        r = simulate(law_design(ex1.design, kind, cell["value"]))
        assert r.metrics.transmissions == cell["sends"] and r.metrics.guaranteed and r.metrics.bracket_held
        half = 0.5 * (r.upper - r.lower)[r.t >= 5.0].max(axis=0)
        assert max(half) <= row["level"]
        assert list(half) == pytest.approx(cell["achieved"], rel=1e-12)


def test_record_cells_search_the_input_band_and_replay_to_their_counts(
    quick: tuple[dict[str, Any], Path], tmp_path: Path
) -> None:
    """Every law on the record (the baselines too) was searched over the same input bands; each cell's count
    and accuracy are what an independent replay of its law, parameter and band gives, with full coverage."""
    rep, _ = quick
    res = rep["scenarios"][2]
    bands = res["input_bands"]
    assert bands[0] == 1.0 and len(bands) == 2 and bands == sorted(bands)  # --quick: declared band, whole range
    scn = equal_accuracy._record(tmp_path)
    row = res["rows"][0]
    spec = scn.spec.with_bound(row["level"])
    for kind in FAMILIES:
        cell = row["laws"][kind]
        if cell is None:
            continue
        assert cell["input_band"] in bands
        d = law_design(scn.design, kind, cell["value"], input_band=cell["input_band"])
        assert d.design_id == cell["design_id"]
        o = scn.runner.run(d)
        assert o.valid and o.violations == 0 and o.sends == cell["sends"]
        got = spec.achieved(o.t - o.t[0], o.upper, o.lower, d.system.C, scn.runner.horizon(d))
        assert list(got) == pytest.approx(cell["achieved"], rel=1e-12) and spec.met(got)


def test_the_targets_are_what_the_counts_imply(quick: tuple[dict[str, Any], Path]) -> None:
    rep, _ = quick
    for s in rep["scenarios"]:
        for row in s["rows"]:
            best = row["best_etpo"]
            for t in row["targets"]:
                for base in BASELINES:
                    cell = row["laws"][base]
                    if t["target"].endswith(f" {base}") and t["target"].startswith("best") and cell and best:
                        b, n = row["laws"][best]["sends"], cell["sends"]
                        assert t["ok"] == (b < n if n > equal_accuracy.HANDFUL else b <= n)
                        assert t["ratio"] == pytest.approx(n / b)


def _row(**sends: int | None) -> dict[str, Any]:
    laws = {k: None if v is None else {"sends": v} for k, v in sends.items()}
    band = [(v["sends"], k) for k, v in laws.items() if v is not None and k in ETPO_LAWS]
    return {"laws": laws, "best_etpo": min(band)[1] if band else None}


def test_the_target_check_fails_where_it_must() -> None:
    win = _targets(_row(relative=40, mixed=None, predictive=20, absolute=60, periodic=300), record=True)
    assert all(t["ok"] for t in win)
    lose = _targets(_row(relative=None, mixed=46, predictive=404, absolute=46, periodic=512), record=True)
    by = {t["target"]: t for t in lose}
    assert not by["best etpo law < absolute"]["ok"] and by["best etpo law < periodic"]["ok"]
    assert (
        not by[">= 2x fewer than absolute"]["ok"]
        and "short of 2x by a factor 2.00" in by[">= 2x fewer than absolute"]["detail"]
    )
    few = {t["target"]: t for t in _targets(_row(relative=5, mixed=None, predictive=9, absolute=5, periodic=205), True)}
    assert few[">= 2x fewer than absolute"]["ok"] is None  # send-on-delta needs a handful: listed, not counted
    assert few[">= 10x fewer than periodic"]["ok"] is True and few["best etpo law <= absolute"]["ok"]
    tie = _targets(_row(relative=3, mixed=None, predictive=None, absolute=3, periodic=3), record=False)
    assert all(t["ok"] for t in tie)  # a handful each: a tie is allowed
    worse = _targets(_row(relative=None, mixed=None, predictive=None, absolute=4, periodic=3), record=False)
    assert [t["ok"] for t in worse] == [False]


def test_wire_bytes_come_from_the_lab_sessions_and_a_fitted_line(
    quick: tuple[dict[str, Any], Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The lab is replaced by a fake with a known cost (1000 B + 200 B per sample): the plans it gets (every law
    at the level but the ones the lab cannot run), the fitted line and the record's estimate follow from it."""
    from etpo.benchmarks import equal_accuracy_wire, packets

    rep, out = quick
    seen: list[packets.CasePlan] = []

    def fake(plans: list[packets.CasePlan], settings: packets.PacketSettings, **_: Any) -> dict[str, Any]:
        seen.extend(plans)
        rows = [{"offline": {"transmissions": p.budget}, "samples_sent": p.budget, "samples_received": p.budget,
                 "payload_bytes": 60 * p.budget, "wire": {"bytes": 1000 + 200 * p.budget}, "accuracy": None}
                for p in plans]  # fmt: skip
        return {"wire_mode": "fake", "wire_method": "fake", "cases": [{"rows": [r]} for r in rows]}

    monkeypatch.setattr(packets, "run_packets", fake)
    scenarios = equal_accuracy.make_scenarios(out, quick=True)
    wire = equal_accuracy_wire.measure_wire(scenarios, rep["scenarios"], wire="loopback", progress=lambda _m: None,
                                            row_index=0)  # fmt: skip
    ex1 = rep["scenarios"][0]["rows"][0]["laws"]
    expected = {k for k, v in ex1.items() if v is not None and k != ZOH and k not in equal_accuracy_wire.LAB_SKIP}
    assert {p.case.design.law.kind for p in seen if p.case.example == "academic"} == expected
    assert all(p.case.design.law.kind not in equal_accuracy_wire.LAB_SKIP for p in seen)
    fit = wire["scenarios"]["example1"]["fit"]
    assert fit["intercept"] == pytest.approx(1000) and fit["slope"] == pytest.approx(200)
    for r in wire["scenarios"]["example1"]["sessions"]:
        assert r["bytes_at_tuned_sends"] == pytest.approx(1000 + 200 * r["tuned_sends"])
    assert not any("not_in_lab" in r for r in wire["scenarios"]["example1"]["sessions"])  # every law runs live now
    assert "predictive" in expected  # the law the lab's sensor could not run before sensor_service/sent_band.py
    rec = wire["scenarios"]["record"]
    assert rec["overhead_per_sample"] == pytest.approx(140)  # 200 B per sample on the wire, 60 B of it payload
    for r in rec["sessions"]:
        assert r["estimated_wire_bytes"] == pytest.approx(1000 + 140 * r["tuned_sends"] + r["payload_bytes"])
        assert 40 * r["tuned_sends"] < r["payload_bytes"] < 200 * r["tuned_sends"]


def test_a_failed_lab_keeps_the_offline_tables_and_says_why(
    quick: tuple[dict[str, Any], Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    from etpo.benchmarks import equal_accuracy_wire, packets
    from etpo.benchmarks.equal_accuracy_report import accuracy_text
    from etpo.processes import ChildError

    rep, out = quick

    def broken(*_a: Any, **_k: Any) -> dict[str, Any]:
        raise ChildError("recorder was not ready within 62 s")

    monkeypatch.setattr(packets, "run_packets", broken)
    wire = equal_accuracy_wire.measure_wire(
        equal_accuracy.make_scenarios(out, quick=True), rep["scenarios"], wire="loopback", progress=lambda _m: None
    )
    assert wire == {"error": "recorder was not ready within 62 s"}
    text = accuracy_text({**rep, "wire": wire})
    assert "the lab failed in this run (recorder was not ready within 62 s)" in text and "| level |" in text
