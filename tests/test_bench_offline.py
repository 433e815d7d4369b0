"""``etpo bench design|simulate|telemetry``: the offline benchmarks run and report whole (no timing thresholds).

Each runs in its smallest form (a few seconds) and the checks read the JSON report: the cases, the
counts and the structure, never how fast the machine was. Bad flag values are one line and exit 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from etpo.benchmarks import design_scaling, simulate_speed, tables, telemetry_cost
from etpo.cli import main as etpo_main

pytestmark = pytest.mark.slow


def _bench(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "etpo", "bench", *args],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
        cwd=cwd,
    )


def _json(*args: str) -> dict[str, Any]:
    proc = _bench(*args, "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def test_design_times_every_size_and_objective_and_certifies_each_gain() -> None:
    report = _json("design", "--quick", "--lmi", "5,10,50", "--lp", "10,2000", "--objectives", "feasible,decay")
    assert report["benchmark"] == "design" and report["quick"] is True
    assert report["machine"]["openblas_threads"] == "1"
    cases = [(r["method"], r["n"], r["objective"]) for r in report["rows"]]
    # --quick drops LMI above 20 and LP above 1000 states; the LMI decay objective stops at 50.
    assert cases == [("lmi", 5, "feasible"), ("lmi", 10, "feasible"), ("lmi", 5, "decay"), ("lmi", 10, "decay"),
                     ("lp", 10, "feasible"), ("lp", 10, "decay")]  # fmt: skip
    for r in report["rows"]:
        assert "error" not in r and r["ok"] and r["status"] == "optimal", r
        assert r["seconds"] > 0 and r["solves"] >= 1 and r["decay"] > 0
    assert report["target"] is None and report["ok"] is True  # the 5000-state target was not run
    text = tables.design_scaling_text(report)
    assert text.count("\n| lmi |") == 4 and text.count("\n| lp |") == 2 and "Target" not in text


@pytest.mark.parametrize(("seconds", "met"), [(2.0, True), (9.0, False)])
def test_the_target_verdict_is_read_from_the_5000_state_lp_row(
    seconds: float, met: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    def timed(method: str, n: int, objective: str) -> dict[str, Any]:
        return {"method": method, "n": n, "objective": objective, "seconds": seconds, "solves": 1,
                "solver": "HiGHS", "status": "optimal", "decay": 0.1, "hurwitz": "copositive", "ok": True}  # fmt: skip

    monkeypatch.setattr(design_scaling, "run_case", timed)
    report = design_scaling.run_design_scaling([], [10, design_scaling.TARGET_N], ["feasible"], progress=print)
    assert report["target"] == {"n": 5000, "seconds": seconds, "limit_seconds": 5.0, "met": met}
    assert report["ok"] is True  # a missed time target is reported, not a failure (as before the move)
    text = tables.design_scaling_text(report | {"machine": _MACHINE, "command": "etpo bench design"})
    assert text.endswith(f"Target: lp n=5000 feasible design in {seconds:.2f} s (< 5 s): {'met' if met else 'MISSED'}.")


_MACHINE = {
    "date_utc": "2026-01-01 00:00:00", "nproc": 2, "cpu_model": "cpu", "load_average": [0.0, 0.0, 0.0],
    "kernel": "k", "python": "3.11", "eclipse_zenoh": "1.10.2", "numpy": "2", "openblas_threads": "1",
}  # fmt: skip


def test_a_design_that_fails_is_a_failed_row_not_ok_and_exit_1(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from etpo.shared.errors import DesignError

    def infeasible(*args: Any, **kwargs: Any) -> Any:
        raise DesignError("infeasible")

    monkeypatch.setattr(design_scaling, "design_gain", infeasible)
    report = design_scaling.run_design_scaling([5], [], ["feasible"], progress=lambda _: None)
    assert report["rows"][0]["error"] == "infeasible" and report["ok"] is False
    text = tables.design_scaling_text(report | {"machine": _MACHINE, "command": "etpo bench design"})
    assert "| lmi | 5 | feasible |" in text and "FAILED: infeasible" in text
    # The command exits 1 when a benchmark's own checks fail, 0 otherwise.
    assert etpo_main(["bench", "design", "--lmi", "5", "--lp", "10", "--objectives", "feasible"]) == 1
    assert "FAILED: infeasible" in capsys.readouterr().out
    monkeypatch.undo()
    assert etpo_main(["bench", "design", "--lmi", "5", "--lp", "10", "--objectives", "feasible"]) == 0


def test_simulate_runs_every_case_with_the_events_of_the_paper_examples() -> None:
    report = _json("simulate", "--quick")
    assert report["repeat"] == 1
    assert [r["case"] for r in report["rows"]] == [label for label, _, _ in simulate_speed.CASES]
    # Event counts are the documented ones (docs/benchmarks.md): 26 for Example 1, 5 for the tanks.
    assert [r["events"] for r in report["rows"]] == [26, 26, 5, 5, 5]
    for r in report["rows"]:
        assert 0 < r["min_s"] <= r["median_s"] and r["first_s"] > 0
        assert r["met"] == (max(r["first_s"], r["median_s"]) < report["target_s"])
    assert report["slowest_s"] == max(max(r["first_s"], r["median_s"]) for r in report["rows"])
    assert report["ok"] == all(r["met"] for r in report["rows"])


def test_telemetry_logs_every_row_of_both_roles_and_drops_nothing(tmp_path: Path) -> None:
    md = tmp_path / "telemetry.md"
    report = _json("telemetry", "--horizon", "5", "--chunk", "500", "--event-every", "1", "--report", str(md))
    assert report["rows_logged"] == 5001 and report["chunk"] == 500
    roles = {r["role"]: r for r in report["roles"]}
    assert set(roles) == set(telemetry_cost.SERIES)
    for role, r in roles.items():
        assert r["calls"] == 11 and r["series"] == telemetry_cost.SERIES[role]  # ceil(5001 / 500)
        assert r["dropped"] == 0 and r["file_bytes"] > 0 and 0 < r["caller_s"] <= r["on_disk_s"]
    assert roles["sensor"]["events"] == 6 and roles["observer"]["events"] == 0  # t = 0, 1, ..., 5
    assert report["ok"] is True
    assert "| sensor | 4 x 5001 | 11 |" in md.read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["design", "--lmi", "5,x"], "--lmi: expected an integer, got 'x'"),
        (["design", "--lp", "0"], "--lp: expected an integer >= 1, got '0'"),
        (["design", "--objectives", "fastest"], "--objectives: expected feasible, decay"),
        (["simulate", "--repeat", "0"], "--repeat: expected an integer >= 1"),
        (["telemetry", "--h", "-1"], "--h: expected a positive number"),
        (["telemetry", "--chunk", "many"], "--chunk: expected an integer"),
        (["simulate", "--report", "/no/such/dir/r.md"], "directory '/no/such/dir' does not exist"),
        (["telemetry", "--workdir", "/tmp/x"], "unrecognized arguments: --workdir"),  # starts no process
    ],
)
def test_bad_offline_bench_flags_are_one_line_and_exit_2(args: list[str], message: str) -> None:
    proc = _bench(*args)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr, proc.stderr
