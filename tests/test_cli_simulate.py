"""``etpo simulate``: the JSON report, the plot, overrides of the law, and one-line errors (exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import tomli_w
from sim_helpers import example1, three_tank

from etpo.cli import main
from etpo.shared.design_file import save_design

REQUIRED_KEYS = {
    "events",
    "transmissions",
    "event_times",
    "min_inter_event_time",
    "zeno_bound",
    "min_upper_margin",
    "min_lower_margin",
    "final_error",
}


@pytest.fixture
def ex1_file(tmp_path: Path) -> Path:
    p = tmp_path / "ex1.toml"
    save_design(example1(0.3), p)
    return p


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["simulate", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_json_report_has_the_documented_keys(ex1_file: Path, capsys) -> None:
    code, out, err = _run(capsys, str(ex1_file), "--json")
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert set(doc) >= REQUIRED_KEYS
    assert doc["events"] == 26 and doc["transmissions"] == 27 and len(doc["event_times"]) == 26
    assert doc["min_inter_event_time"] >= doc["zeno_bound"] > 0
    assert doc["min_upper_margin"] >= 0 and doc["min_lower_margin"] >= 0 and doc["bracket_held"] is True
    assert doc["log"][0]["reason"] == "initial" and doc["log"][1]["reason"] == "upper"


def test_rule_and_overrides_change_the_run(ex1_file: Path, capsys) -> None:
    code, out, _ = _run(capsys, str(ex1_file), "--json", "--rule", "paper", "--xhat0", "1.2,1.8")
    doc = json.loads(out)
    assert code == 1 and doc["events"] == 23 and doc["min_upper_margin"] < -0.2 and doc["bracket_held"] is False
    assert doc["event_law"]["rule"] == "paper" and doc["settings"]["xhat0"] == [1.2, 1.8]
    code, out, _ = _run(capsys, str(ex1_file), "--json", "--horizon", "5", "--monitor", "sampled", "--h", "0.01")
    doc = json.loads(out)
    assert code == 1 and doc["settings"]["horizon"] == 5.0 and all(t <= 5.0 for t in doc["event_times"])  # sampled
    assert all(abs(t / 0.01 - round(t / 0.01)) < 1e-6 for t in doc["event_times"])


def test_guards_from_the_command_line(ex1_file: Path, capsys) -> None:
    code, out, _ = _run(capsys, str(ex1_file), "--json", "--x0", "0,1.8", "--min-inter-event", "0.05")
    doc = json.loads(out)
    assert code == 1 and doc["min_inter_event_time"] >= 0.05 - 1e-12 and doc["reasons"]["late"] >= 1
    assert doc["guaranteed"] is False
    code, out, _ = _run(capsys, str(ex1_file), "--json", "--x0", "0,1.8", "--abs-threshold", "1e-3")
    assert code == 0 and json.loads(out)["guaranteed"] is True


def test_text_report_and_plot(ex1_file: Path, tmp_path: Path, capsys) -> None:
    png = tmp_path / "run.png"
    code, out, _ = _run(capsys, str(ex1_file), "--plot", str(png))
    assert code == 0
    assert "26 triggered" in out and "Theorem 2 bound" in out and "[guaranteed]" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_nonlinear_three_tank_from_a_design_file(tmp_path: Path, capsys) -> None:
    p = tmp_path / "tank.toml"
    save_design(three_tank(L=[[0.001], [0.002], [0.0]]), p)
    code, out, _ = _run(capsys, str(p), "--json", "--plant", "nonlinear")
    doc = json.loads(out)
    assert code == 1 and doc["events"] == 5  # not guaranteed on the nonlinear plant: exit 1
    assert any("nonlinear" in n for n in doc["guarantee_notes"])


def _swap_plant(src: Path, dst: Path, plant: dict) -> Path:
    raw = tomllib.loads(src.read_text())
    raw["plant"] = plant
    dst.write_text(tomli_w.dumps(raw))
    return dst


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--x0", "1,2,3"], "--x0 must have 2 entries"),
        (["--x0=-1,2"], "non-negative"),
        (["--x0", "nan,2"], "finite"),
        (["--xhat0", "1,x"], "--xhat0 must be 2 comma-separated numbers"),
        (["--horizon", "nan"], "horizon"),
        (["--h", "0", "--monitor", "sampled"], "h must be positive"),
        (["--abs-threshold", "-1"], "abs_threshold"),
        (["--noise", "0.01"], "sampled"),
        (["--plant", "nonlinear"], "three-tank"),
        (["--plot", "/nonexistent-dir/x.png"], "does not exist"),
        (["--plot", "run.jpeg"], "must end in"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(ex1_file: Path, capsys, argv: list[str], message: str) -> None:
    code, out, err = _run(capsys, str(ex1_file), *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_a_zeno_start_is_warned_once_then_the_storm_is_stopped(ex1_file: Path, capsys) -> None:
    code, out, err = _run(capsys, str(ex1_file), "--x0", "0,1.8", "--max-events", "20")
    lines = err.splitlines()
    assert code == 2 and out == "" and len(lines) == 2 and "Traceback" not in err
    assert lines[0].startswith("etpo simulate: warning: output y1 is 0 at the start") and "--abs-threshold" in lines[0]
    assert "firing without bound" in lines[1]


def test_exit_code_is_1_when_the_bracket_breaks_and_0_when_it_holds(ex1_file: Path, capsys) -> None:
    code, out, err = _run(capsys, str(ex1_file), "--xhat0", "1.0,1.8")  # the upper estimate starts below x1
    assert code == 1 and "bracket:  BROKEN" in out and "[not guaranteed]" in out and err == ""
    code, out, err = _run(capsys, str(ex1_file))
    assert code == 0 and "bracket:  held" in out and "[guaranteed]" in out and err == ""


def test_design_file_from_another_plant(ex1_file: Path, tmp_path: Path, capsys) -> None:
    # The same shapes, another plant: the content hash no longer matches.
    raw = tomllib.loads(ex1_file.read_text())
    other = _swap_plant(ex1_file, tmp_path / "other.toml", {**raw["plant"], "A": [[-2.0, 1.0], [0.5, -1.0]]})
    code, _, err = _run(capsys, str(other))
    assert code == 2 and "does not match its content" in err and err.count("\n") == 1
    # The [plant] table of the three-tank design: the gain and the scenario do not fit.
    tank_design = tmp_path / "tank_design.toml"
    save_design(three_tank(), tank_design)
    tank = _swap_plant(ex1_file, tmp_path / "tank.toml", tomllib.loads(tank_design.read_text())["plant"])
    code, _, err = _run(capsys, str(tank))
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "must have 3" in err
    # A plant file is not a design file.
    code, _, err = _run(capsys, str(Path(__file__).parent.parent / "examples" / "academic.toml"))
    assert code == 2 and "not a design file" in err
    code, _, err = _run(capsys, str(tmp_path / "missing.toml"))
    assert code == 2 and "does not exist" in err


def test_console_entry_point(ex1_file: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "etpo", "simulate", str(ex1_file), "--json", "--horizon", "3"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert set(json.loads(proc.stdout)) >= REQUIRED_KEYS
    bad = subprocess.run(
        [sys.executable, "-m", "etpo", "simulate", str(ex1_file), "--x0", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


def test_autonomous_design_file_round_trips(ex1_file: Path) -> None:
    """Regression: Scenario.to_dict wrote an empty input table for an autonomous plant (m = 0), which
    load_design then rejected ("scenario.input is given but the plant has no inputs")."""
    from etpo.shared.design_file import load_design

    raw = tomllib.loads(ex1_file.read_text())
    assert "input" not in raw["scenario"]
    d = load_design(ex1_file)
    assert d.system.m == 0 and d.design_id == example1(0.3).design_id
