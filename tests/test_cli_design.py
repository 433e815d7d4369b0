"""``etpo design``, ``etpo check``, ``etpo sweep``: outputs, exit codes, and every bad-input path.

A few commands run as real subprocesses (the installed console entry point and
``python -m etpo.design_tool``); the rest run in-process through :func:`etpo.cli.main`.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from etpo.cli import main
from etpo.design_tool.cli_sweep import sweep_rows
from etpo.shared.design_file import load_design
from etpo.shared.plant_file import load_plant_file

ROOT = Path(__file__).resolve().parents[1]
ACADEMIC = str(ROOT / "examples" / "academic.toml")
TANKS = str(ROOT / "examples" / "three_tank.toml")
PAPER = ["--gain", "0.9037,0", "--alpha", "0.3", "--beta", "1.5", "--P", "0.3655,1.1736", "--Q", "0.4056,0.9079"]


def _etpo(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "etpo", *args], capture_output=True, text=True, timeout=120, cwd=ROOT, check=False
    )


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse usage errors exit through the parser
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _write(tmp_path: Path, text: str, name: str = "plant.toml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# -- subprocesses -------------------------------------------------------------------------------------


def test_design_json_from_the_command_line() -> None:
    proc = _etpo("design", ACADEMIC, "--alpha", "0.3", "--beta", "1.5", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["feasible"] is True
    assert set(out["checks"]) == {"metzler", "nonnegative_gain", "hurwitz", "lmi"} and all(out["checks"].values())
    assert np.array(out["L"]).shape == (2, 1) and out["L"][1] == [0.0]
    assert out["zeno_bound"] == pytest.approx(0.0699, abs=5e-5)
    assert out["decay_rate"] == pytest.approx(1.0, abs=1e-6)
    assert out["lambda"] == pytest.approx(1.0 + out["L"][0][0])
    assert proc.stderr == ""


def test_python_m_design_tool_is_etpo_design() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "etpo.design_tool",
            ACADEMIC,
            "--alpha",
            "0.5",
            "--beta",
            "1.5",
            "--method",
            "lp",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["method"] == "lp" and out["checks"]["lmi"] is None and out["solver"].startswith("HiGHS")


def test_paper_solution_is_certified_by_etpo_check() -> None:
    proc = _etpo("check", ACADEMIC, *PAPER, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["ok"] is True and out["lmi_source"] == "given"
    assert out["lmi_max_eig"] == pytest.approx(-0.0332, abs=1e-4) and out["lambda"] == pytest.approx(1.9037)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["design", "missing.toml", "--alpha", "0.3", "--beta", "1.5"], "does not exist"),
        (["design", ACADEMIC, "--alpha", "0", "--beta", "1.5"], "alpha must be > 0"),
        (["check", ACADEMIC, "--gain", "1,2,3"], "--gain has the wrong shape"),
    ],
)
def test_bad_input_from_the_command_line_is_one_line_and_exit_2(args: list[str], needle: str) -> None:
    proc = _etpo(*args)
    assert proc.returncode == 2
    assert needle in _one_line_error(proc.stderr) and proc.stdout == ""


# -- etpo design ------------------------------------------------------------------------------------


def test_design_report_lists_the_gain_and_the_certificate(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "design", ACADEMIC, "--alpha", "0.3", "--beta", "1.5", "--method", "lp")
    assert code == 0 and err == ""
    assert "HiGHS" in out and "certificate: metzler yes, nonnegative_gain yes, hurwitz yes, lmi not checked" in out
    assert "Theorem 2 bound" in out and "0.0698713" in out


def test_design_writes_a_design_file_that_check_accepts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "design.toml"
    code, out, _ = _run(
        capsys, "design", ACADEMIC, "--alpha", "0.3", "--beta", "1.5", "--rule", "paper", "-o", str(target), "--json"
    )
    assert code == 0
    info = json.loads(out)
    design = load_design(target)
    assert design.design_id == info["design_id"] and design.law.rule == "paper"
    assert np.allclose(design.L, info["L"])
    # The stored P, Q re-certify the LMI; the event law comes from the design file.
    code, out, _ = _run(capsys, "check", ACADEMIC, "--gain-file", str(target), "--json")
    checked = json.loads(out)
    assert code == 0 and checked["ok"] and checked["lmi_source"] == "given"


def test_design_decay_on_the_three_tanks_reports_the_limiting_tank(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "design", TANKS, "--alpha", "0.5", "--beta", "1.5", "--objective", "decay")
    assert code == 0 and err == ""
    assert "H3 decays at its own rate" in out
    assert "not observable but is detectable" in out  # the model's finding is in the report, not on stderr


def test_design_verbose_shows_progress_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "design", ACADEMIC, "--alpha", "0.3", "--beta", "1.5", "--method", "lp", "-v")
    assert code == 0 and "lp sigma=0: optimal, certified" in err


@pytest.mark.parametrize(
    ("plant", "flags", "needle"),
    [
        ("[plant\nA = 1", [], "is not valid TOML"),
        ("[plant]\nA = [[-1.0, -0.3], [0.0, -1.0]]\nC = [[1.0, 0.0]]", [], "A is not Metzler: A[0,1] = -0.3"),
        ("[plant]\nA = [[-1.0, 3.0], [0.0, -1.0]]\nC = [[1.0, -1.0]]", [], "C must be non-negative: C[0,1] = -1"),
        ("[plant]\nA = [[-1.0, nan], [0.0, -1.0]]\nC = [[1.0, 0.0]]", [], "A[0,1] = nan is not a finite number"),
        ("[plant]\nA = [[0.5, 0.0], [1.0, -1.0]]\nC = [[1.0, 0.0]]", [], "is not Hurwitz"),
        ("[plant]\nA = [[0.5, 0.0], [1.0, -1.0]]\nC = [[1.0, 0.0]]", ["--method", "lp"], "is not Hurwitz"),
        (None, ["--beta", "1.0"], "beta must be > 1"),
        (None, ["--beta", "0.5"], "beta must be > 1"),
        (None, ["--alpha", "-1"], "alpha must be > 0"),
        (None, ["--alpha", "nan"], "alpha must be a finite number"),
        (None, ["--alpha", "x"], "invalid float value: 'x'"),
        (None, ["--method", "bmi"], "invalid choice: 'bmi'"),
        (None, ["--max-decay", "-1", "--objective", "decay"], "max_decay must be a positive number"),
        (None, ["--abs-threshold", "-1"], "abs_threshold must be >= 0"),
    ],
)
def test_design_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], plant: str | None, flags: list[str], needle: str
) -> None:
    path = ACADEMIC if plant is None else _write(tmp_path, plant)
    args = ["design", path, "--alpha", "0.3", "--beta", "1.5", *flags]  # later flags override
    code, out, err = _run(capsys, *args)
    assert code == 2 and out == ""
    assert needle in _one_line_error(err)


def test_design_of_a_directory_is_an_input_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "design", str(tmp_path), "--alpha", "0.3", "--beta", "1.5")
    assert code == 2 and "is a directory" in _one_line_error(err)


def test_infeasible_design_with_json_prints_feasible_false(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, "[plant]\nA = [[0.5, 0.0], [1.0, -1.0]]\nC = [[1.0, 0.0]]")
    code, out, err = _run(capsys, "design", path, "--alpha", "0.3", "--beta", "1.5", "--json")
    assert code == 2
    assert json.loads(out)["feasible"] is False
    assert "not Hurwitz" in _one_line_error(err)


def test_design_output_to_an_unwritable_place_is_an_input_error(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "design", ACADEMIC, "--alpha", "0.3", "--beta", "1.5", "-o", "/nonexistent/d.toml")
    assert code == 2 and "cannot write design file" in _one_line_error(err)


# -- etpo check ---------------------------------------------------------------------------------------


def test_check_names_the_offending_entry_and_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "check", ACADEMIC, "--gain", "0.9037,0.3")
    assert code == 1 and err == ""
    assert "failed: A - L C is not Metzler: entry [1,0] = -0.3 < -1e-09" in out


def test_check_json_of_the_paper_three_tank_gain(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(
        capsys, "check", TANKS, "--gain", "0.0176,0.0104,0", "--alpha", "0.5", "--beta", "1.5", "--json"
    )
    res = json.loads(out)
    assert code == 1 and res["ok"] is False and res["checks"]["metzler"] is False
    assert res["failures"][0].startswith("A - L C is not Metzler: entry [0,1] = -0.0176")


def test_check_constructs_p_and_q_for_the_lmi(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "check", ACADEMIC, "--gain", "0,0", "--alpha", "0.3", "--beta", "1.5", "--json")
    res = json.loads(out)
    assert code == 0 and res["ok"] and res["checks"]["lmi"] is True and res["lmi_source"] == "constructed"


def test_check_without_an_event_law_skips_the_lmi(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "check", ACADEMIC, "--gain", "0.9037,0", "--json")
    res = json.loads(out)
    assert code == 0 and res["checks"]["lmi"] is None and res["zeno_bound"] is None


def test_check_a_decay_rate(capsys: pytest.CaptureFixture[str]) -> None:
    ok, _, _ = _run(capsys, "check", ACADEMIC, "--gain", "0.9037,0", "--sigma", "0.9")
    too_fast, out, _ = _run(capsys, "check", ACADEMIC, "--gain", "0.9037,0", "--sigma", "1.0")
    assert ok == 0 and too_fast == 1 and "A - L C + 1 I is not Hurwitz" in out


def test_check_reads_toml_and_text_gain_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = _write(tmp_path, "L = [[0.9037], [0.0]]\nP = [0.3655, 1.1736]\nQ = [0.4056, 0.9079]\n", "gain.toml")
    code, out, _ = _run(capsys, "check", ACADEMIC, "--gain-file", toml, "--alpha", "0.3", "--beta", "1.5", "--json")
    assert code == 0 and json.loads(out)["lmi_max_eig"] == pytest.approx(-0.0332, abs=1e-4)
    text = _write(tmp_path, "0.9037, 0\n", "gain.txt")
    code, out, _ = _run(capsys, "check", ACADEMIC, "--gain-file", text, "--json")
    assert code == 0 and json.loads(out)["L"] == [[0.9037], [0.0]]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--gain", "1,2,3"], "--gain has the wrong shape: the plant has 2 states and 1 output(s)"),
        (["--gain", "1,0;0,1"], "--gain has the wrong shape"),
        (["--gain", "1,abc"], "--gain must be numbers separated by ',' and ';'"),
        (["--gain", "nan,0"], "--gain must be finite numbers"),
        (["--gain", "0.9,0", "--alpha", "0.3"], "give both --alpha and --beta"),
        (["--gain", "0.9,0", "--alpha", "0.3", "--beta", "1"], "beta must be > 1"),
        (["--gain", "0.9,0", "--P", "1,1"], "give both --P and --Q"),
        (["--gain", "0.9,0", "--P", "1,1", "--Q", "1,1"], "needs --alpha and --beta"),
        (["--gain", "0.9,0", "--alpha", "0.3", "--beta", "1.5", "--P", "1", "--Q", "1,1"], "--P must have 2 entries"),
        (["--gain", "0.9,0", "--sigma", "-1"], "--sigma must be a number >= 0"),
        (["--gain-file", "/nonexistent/gain.toml"], "does not exist"),
        ([], "one of the arguments --gain --gain-file is required"),
    ],
)
def test_check_bad_input_is_one_line_and_exit_2(
    capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    code, out, err = _run(capsys, "check", ACADEMIC, *args)
    assert code == 2 and out == ""
    assert needle in _one_line_error(err)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("K = [[1.0]]\n", "has no L entry"),
        ('L = ["a", "b"]\n', "L must be a list of numbers"),
        ("L = [[1.0, 2.0, 3.0]]\n", "the plant has 2 states and 1 output(s)"),
        ("one two", "must be numbers separated by"),
    ],
)
def test_check_bad_gain_files(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, needle: str) -> None:
    path = _write(tmp_path, content, "gain.toml")
    code, _, err = _run(capsys, "check", ACADEMIC, "--gain-file", path)
    assert code == 2 and needle in _one_line_error(err)


def test_check_bad_plant_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, "[plant]\nA = [[-1.0, -2.0], [0.0, -1.0]]\nC = [[1.0, 0.0]]")
    code, _, err = _run(capsys, "check", path, "--gain", "0,0")
    assert code == 2 and "A is not Metzler" in _one_line_error(err)


# -- etpo sweep ---------------------------------------------------------------------------------------


def test_sweep_json_has_one_row_per_alpha_and_progress_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "sweep", ACADEMIC, "--alpha", "0.3,0.5,0.9,1", "--beta", "1.5", "--json")
    assert code == 0
    rows = json.loads(out)["rows"]
    assert [r["alpha"] for r in rows] == [0.3, 0.5, 0.9, 1.0]
    assert [round(r["zeno_bound"], 4) for r in rows] == [0.0699, 0.1009, 0.1434, 0.1514]
    assert all(r["feasible"] and r["decay_rate"] == pytest.approx(1.0, abs=1e-6) for r in rows)
    assert all(r["lambda"] == pytest.approx(1.0 + r["L"][0][0]) for r in rows)
    assert "[4/4] alpha = 1: done" in err


def test_sweep_table(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "sweep", ACADEMIC, "--alpha", "0.3,1", "--beta", "1.5", "--method", "lp")
    lines = out.strip().splitlines()
    assert code == 0 and lines[0].split()[:2] == ["alpha", "lambda"] and len(lines) == 3


@pytest.mark.parametrize(
    ("alpha", "needle"), [("0.3,x", "--alpha must be comma-separated numbers"), ("0.3,-1", "alpha must be > 0")]
)
def test_sweep_bad_alpha_list(capsys: pytest.CaptureFixture[str], alpha: str, needle: str) -> None:
    code, out, err = _run(capsys, "sweep", ACADEMIC, "--alpha", alpha, "--beta", "1.5")
    assert code == 2 and out == "" and needle in _one_line_error(err)


def test_sweep_rows_takes_extra_columns() -> None:
    pf = load_plant_file(ACADEMIC)
    rows = sweep_rows(pf, [0.3, 0.9], 1.5, "lp", "feasible", extra=lambda d: {"id_again": d.design_id, "n": d.system.n})
    assert [r["n"] for r in rows] == [2, 2] and all(r["id_again"] == r["design_id"] for r in rows)


def test_sweep_of_an_unstable_plant_fails_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, "[plant]\nA = [[0.5, 0.0], [1.0, -1.0]]\nC = [[1.0, 0.0]]")
    code, out, err = _run(capsys, "sweep", path, "--alpha", "0.3,0.5", "--beta", "1.5")
    assert code == 2 and out == ""
    assert "no alpha gave a design" in err.strip().splitlines()[-1] and "Traceback" not in err
