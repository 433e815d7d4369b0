"""``etpo bench soak``: the CI run of the soak (real processes), and its verdict on runs that must fail.

The smoke run is the quick soak (50 plants x 60 s of plant time at speed 0, two sensors, two
observers, about 15 s); the full run's numbers are in docs/reliability.md. The verdict tests feed
:func:`etpo.benchmarks.soak_checks.soak_verdict` a clean run, then the same run broken one way at a time.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from etpo.benchmarks.soak_checks import FINAL_TOL, soak_verdict

IDS = ["soak0-0", "soak0-1", "soak1-0"]
UP, LO = [1.0, 2.0, 3.0], [0.5, 1.0, 1.5]


def _bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "etpo", "bench", "soak", *args], capture_output=True, text=True, timeout=240, check=False
    )


@pytest.mark.network
@pytest.mark.slow
def test_quick_soak_passes_every_check_and_writes_its_report(tmp_path: Path) -> None:
    work = tmp_path / "soak"
    res = _bench("--quick", "--json", "--workdir", str(work))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    report = json.loads(res.stdout)
    assert report["benchmark"] == "soak" and report["quick"] is True and report["ok"] is True
    c = report["config"]
    assert (c["plants"], c["horizon"], c["speed"], c["sensors"], c["observers"]) == (50, 60.0, 0.0, 2, 2)
    assert all(report["checks"].values()), report["checks"]
    assert len(report["checks"]) == 8
    assert report["lost"] == 0 and report["worst_final_diff"] <= FINAL_TOL
    assert report["samples_sent"] > 50 * 30
    spp = report["samples_per_plant"]
    assert spp["min"] <= spp["mean"] <= spp["max"] and spp["min"] > 0
    assert set(report["memory"]) == {"router", "observer0", "observer1", "sensor0", "sensor1"}
    assert json.loads((work / "soak.json").read_text())["checks"] == report["checks"]
    for name in ("router.log", "design.toml", "sensor0.json", "sensor1.json", "observer0.json", "observer1.json"):
        assert (work / name).is_file(), name


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sensors", "2", "--observers", "3"], "--observers 3: must be 1 or equal to --sensors (2)"),
        (["--plants", "1", "--sensors", "2"], "--plants 1: must be at least --sensors (2)"),
        (["--warmup", "1.5"], "--warmup 1.5: must be a fraction in [0, 1)"),
        (["--speed", "-1"], "--speed: expected a number >= 0"),
        (["--plants", "zero"], "--plants: expected an integer"),
    ],
)
def test_bad_soak_flags_are_one_line_and_exit_2_before_anything_starts(
    args: list[str], message: str, tmp_path: Path
) -> None:
    res = _bench(*args, "--workdir", str(tmp_path / "w"))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "w" / "router.log").exists()


def _clean() -> dict[str, Any]:
    sensors = [
        {"plants": {"soak0-0": {"samples_sent": 5}, "soak0-1": {"samples_sent": 6}}},
        {"plants": {"soak1-0": {"samples_sent": 7}}},
    ]
    observers = [
        {"plants": {pid: _followed(n) for pid, n in (("soak0-0", 5), ("soak0-1", 6))}, "internal_errors": 0},
        {"plants": {"soak1-0": _followed(7)}, "internal_errors": 0},
    ]
    refs = [(UP, LO, 5), (UP, LO, 6), (UP, LO, 7)]
    memory = {"router": {"growth_after_warmup_mb": 1.0}, "sensor0": {"growth_after_warmup_mb": -3.0}}
    return {"sensors": sensors, "observers": observers, "refs": refs, "memory": memory}


def _followed(accepted: int) -> dict[str, Any]:
    return {"received": {"accepted": accepted}, "lost": 0, "status": "ended", "final": {"upper": UP, "lower": LO}}


def _verdict(run: dict[str, Any]) -> dict[str, Any]:
    return soak_verdict(IDS, run["sensors"], run["observers"], run["refs"], run["memory"], rss_growth_mb=32.0)


def test_a_clean_run_passes_every_check() -> None:
    v = _verdict(_clean())
    assert v["ok"] is True and all(v["checks"].values()) and v["lost"] == 0 and v["worst_final_diff"] == 0.0
    assert v["problems"]["missing"] == [] and v["problems"]["rss_grew"] == {}


def _break_missing(run: dict[str, Any]) -> None:
    del run["observers"][1]["plants"]["soak1-0"]


def _break_duplicate(run: dict[str, Any]) -> None:
    run["observers"][1]["plants"]["soak0-0"] = _followed(5)


def _break_accepted(run: dict[str, Any]) -> None:
    run["observers"][0]["plants"]["soak0-1"]["received"] = {"accepted": 5, "rejected": 1}


def _break_lost(run: dict[str, Any]) -> None:
    run["observers"][0]["plants"]["soak0-1"]["lost"] = 1


def _break_ended(run: dict[str, Any]) -> None:
    run["observers"][1]["plants"]["soak1-0"]["status"] = "stale"


def _break_count(run: dict[str, Any]) -> None:
    run["refs"][2] = (UP, LO, 8)


def _break_final(run: dict[str, Any]) -> None:
    run["observers"][0]["plants"]["soak0-0"]["final"]["lower"] = [0.5, 1.0, 1.5 + 10 * FINAL_TOL]


def _break_memory(run: dict[str, Any]) -> None:
    run["memory"]["observer0"] = {"growth_after_warmup_mb": 40.0}


def _break_internal(run: dict[str, Any]) -> None:
    run["observers"][0]["internal_errors"] = 2


@pytest.mark.parametrize(
    ("breaker", "check", "problem"),
    [
        (_break_missing, "every plant followed once", ("missing", ["soak1-0"])),
        (_break_duplicate, "every plant followed once", ("duplicates", 1)),
        (_break_accepted, "accepted == sent for every plant", ("bad_counts", ["soak0-1"])),
        (_break_lost, "no sample lost", None),
        (_break_ended, "every session ended", ("not_ended", ["soak1-0"])),
        (_break_count, "sent == offline count for every plant", ("count_diff", ["soak1-0"])),
        (_break_final, f"final == offline to {FINAL_TOL:g}", ("mismatched", ["soak0-0"])),
        (_break_memory, "rss growth <= 32 MB after warm-up", ("rss_grew", {"observer0": 40.0})),
        (_break_internal, "no internal error", None),
    ],
)
def test_each_broken_run_fails_exactly_its_check(breaker: Any, check: str, problem: tuple[str, Any] | None) -> None:
    run = copy.deepcopy(_clean())
    breaker(run)
    v = _verdict(run)
    assert v["ok"] is False
    assert [name for name, passed in v["checks"].items() if not passed] == [check]
    if problem is not None:
        assert v["problems"][problem[0]] == problem[1]
