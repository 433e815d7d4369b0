"""The declared schema of plant and design files (issue 13): misspelt keys, every constraint that a
later command would check, one-line errors, the hazard warnings, and the generated reference."""

from __future__ import annotations

import math
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sim_helpers import example1

from etpo.cli import main
from etpo.shared.design_file import EventLawConfig, load_design, save_design
from etpo.shared.design_schema import DESIGN_TABLES
from etpo.shared.errors import InputError
from etpo.shared.model import PositiveSystem
from etpo.shared.plant_file import Scenario, load_plant_file, parse_plant
from etpo.shared.plant_hazards import hazard_warnings, unseen_states
from etpo.shared.plant_schema import PLANT_TABLES
from etpo.shared.schema_base import nearest_key
from etpo.shared.schema_doc import markdown_reference

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
DOC = ROOT / "docs" / "plant_file.md"
ACADEMIC = tomllib.loads((EXAMPLES / "academic.toml").read_text())
TANK = tomllib.loads((EXAMPLES / "three_tank.toml").read_text())
LAW = ["--alpha", "0.3", "--beta", "1.5"]


def _write(tmp_path: Path, doc: dict[str, Any], name: str = "p.toml") -> Path:
    path = tmp_path / name
    path.write_text(tomli_w.dumps(doc))
    return path


def _with(doc: dict[str, Any], table: str, **changes: Any) -> dict[str, Any]:
    """A copy of ``doc`` with keys of ``table`` set (a value of None deletes the key)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    node = out.setdefault(table, {})
    for k, v in changes.items():
        if v is None:
            node.pop(k, None)
        else:
            node[k] = v
    return out


def _renamed(doc: dict[str, Any], table: str | None, old: str, new: str) -> dict[str, Any]:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    node = out if table is None else out[table]
    node[new] = node.pop(old)
    return out


def _cli(capsys, *argv: str) -> tuple[int, str, list[str]]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err.splitlines()


# -- misspelt keys ---------------------------------------------------------------------------------

MISSPELT = [
    (ACADEMIC, None, "scenario", "scenaro", "unknown key 'scenaro' (did you mean 'scenario'?)"),
    (ACADEMIC, "plant", "state_names", "state_name", "unknown key 'plant.state_name' (did you mean 'state_names'?)"),
    (ACADEMIC, "plant", "C", "c", "unknown key 'plant.c' (did you mean 'C'?)"),
    (ACADEMIC, "scenario", "x0", "X0", "unknown key 'scenario.X0' (did you mean 'x0'?)"),
    (ACADEMIC, "scenario", "horizon", "horizonn", "unknown key 'scenario.horizonn' (did you mean 'horizon'?)"),
    (TANK, "three_tank", "H2max", "H2_max", "unknown key 'three_tank.H2_max' (did you mean 'H2max'?)"),
    (TANK, "three_tank", "alpha1", "Alpha1", "unknown key 'three_tank.Alpha1' (did you mean 'alpha1'?)"),
]


@pytest.mark.parametrize(("doc", "table", "old", "new", "message"), MISSPELT, ids=[m[3] for m in MISSPELT])
@pytest.mark.parametrize("command", ["design", "check"])
def test_a_misspelt_plant_file_key_is_one_line_naming_it_and_the_nearest_key(
    tmp_path: Path, capsys, command: str, doc: dict[str, Any], table: str | None, old: str, new: str, message: str
) -> None:
    path = _write(tmp_path, _renamed(doc, table, old, new))
    gain = ["--gain", "0.9,0"] if doc is ACADEMIC else ["--gain", "0.001,0.002,0"]
    code, out, err = _cli(capsys, command, str(path), *(LAW if command == "design" else gain))
    assert code == 2 and out == "" and len(err) == 1, err
    assert message in err[0] and "Traceback" not in err[0]
    # The correctly spelt file is accepted: the key, not the file, is the problem.
    assert parse_plant(doc, "ok.toml", warn=False).system.n in (2, 3)


def test_a_key_in_the_three_tank_units_table_is_checked_too() -> None:
    doc = _with(TANK, "three_tank", units={"H10": "m", "h20": "cm"})
    with pytest.raises(InputError, match=r"unknown key 'three_tank\.units\.h20' \(did you mean 'H20'\?\)"):
        parse_plant(doc, "t.toml", warn=False)
    with pytest.raises(InputError, match=r"unknown three_tank\.units\.H10 'km' \(use 'cm', 'm' or 'mm'\)"):
        parse_plant(_with(TANK, "three_tank", units={"H10": "km"}), "t.toml", warn=False)


@pytest.mark.parametrize(
    ("table", "old", "new", "message"),
    [
        ("design", "L", "l", "unknown key 'design.l' (did you mean 'L'?)"),
        ("event_law", "alpha", "alpah", "unknown key 'event_law.alpah' (did you mean 'alpha'?)"),
        ("event_law", "abs_threshold", "ABS_THRESHOLD", "unknown key 'event_law.ABS_THRESHOLD' (did you mean"),
        ("scenario", "xhat0", "x_hat0", "unknown key 'scenario.x_hat0' (did you mean 'xhat0'?)"),
        ("plant", "output_names", "outputs", "unknown key 'plant.outputs'"),
    ],
)
def test_a_misspelt_design_file_key_is_refused_by_every_reader(
    tmp_path: Path, capsys, table: str, old: str, new: str, message: str
) -> None:
    good = tmp_path / "good.toml"
    save_design(example1(0.3), good)
    raw = tomllib.loads(good.read_text())
    path = _write(tmp_path, _renamed(raw, table, old, new), "bad.toml")
    for command in ("simulate", "observer", "sensor"):
        code, _, err = _cli(capsys, command, str(path))
        assert code == 2 and len(err) == 1 and message in err[0], (command, err)
    assert load_design(good).design_id == "c98657e4f79ead48"  # the id of Example 1 (issue 17: covers xhat0, xlow0)


def test_nearest_key_prefers_a_case_insensitive_match_then_difflib() -> None:
    keys = ["x0", "xhat0", "xlow0", "horizon", "input"]
    assert nearest_key("X0", keys) == "x0"
    assert nearest_key("XHAT0", keys) == "xhat0"
    assert nearest_key("horizn", keys) == "horizon"
    assert nearest_key("inputs", keys) == "input"
    assert nearest_key("colour", keys) is None


def test_without_a_near_key_the_message_lists_the_valid_keys() -> None:
    with pytest.raises(InputError) as info:
        parse_plant(_with(ACADEMIC, "scenario", colour=1.0), "p.toml")
    assert str(info.value) == ("p.toml: unknown key 'scenario.colour' (valid keys: horizon, input, x0, xhat0, xlow0)")


def test_an_unknown_event_law_key_in_a_gain_file_is_refused() -> None:
    with pytest.raises(InputError, match=r"^unknown key 'event_law\.gamma' \(valid keys: abs_threshold, alpha, "):
        EventLawConfig.from_dict({"alpha": 0.3, "beta": 1.5, "gamma": 2.0})
    with pytest.raises(InputError, match=r"^event_law\.alpha must be > 0, got -0\.3$"):
        EventLawConfig.from_dict({"alpha": -0.3, "beta": 1.5})
    assert EventLawConfig.from_dict({"alpha": 0.3, "beta": 1.5}).rule == "positive"


# -- constraints that later commands check -----------------------------------------------------------

_B = {"B": [[1.0], [0.0]]}
CONSTRAINTS = [
    ("negative input", _with(_with(ACADEMIC, "plant", **_B), "scenario", input=[-1.0]),
     "scenario.input.values[0][0] must be non-negative, got -1.0"),
    ("negative input in a schedule", _with(_with(ACADEMIC, "plant", **_B), "scenario",
                                           input={"times": [0.0, 2.0], "values": [[1.0], [-0.5]]}),
     "scenario.input.values[1][0] must be non-negative, got -0.5"),
    ("input times not increasing", _with(_with(ACADEMIC, "plant", **_B), "scenario",
                                         input={"times": [0.0, 0.0], "values": [[1.0], [0.5]]}),
     "scenario.input.times must be strictly increasing"),
    ("xhat0 below x0", _with(ACADEMIC, "scenario", xhat0=[2.0, 1.0]),
     "scenario.xhat0[1] = 1 < scenario.x0[1] = 1.8: the upper estimate starts below the state"),
    ("xhat0 below the default x0", _with(ACADEMIC, "scenario", x0=None, xhat0=[0.5, 2.0]),
     "scenario.xhat0[0] = 0.5 < scenario.x0[0] = 1"),
    ("xlow0 above x0", _with(ACADEMIC, "scenario", xlow0=[1.3, 0.0]),
     "scenario.x0[0] = 1.2 < scenario.xlow0[0] = 1.3: the lower estimate starts above the state"),
    ("plant name with a space", _with(ACADEMIC, "plant", name="my plant"), "plant.name: invalid plant id 'my plant'"),
    ("plant name with a wildcard", _with(ACADEMIC, "plant", name="tank*"), "plant.name: invalid plant id 'tank*'"),
    ("A not square", _with(ACADEMIC, "plant", A=[[-1.0, 3.0]]), "plant.A must be square"),
    ("C of the wrong width", _with(ACADEMIC, "plant", C=[[1.0, 0.0, 0.0]]), "plant.C must have 2 columns"),
    ("B of the wrong height", _with(ACADEMIC, "plant", B=[[1.0], [0.0], [0.0]]), "plant.B must have 2 rows"),
    ("state names too few", _with(ACADEMIC, "plant", state_names=["x1"]), "plant.state_names must list 2 names"),
    ("output names too many", _with(ACADEMIC, "plant", output_names=["y1", "y2"]),
     "plant.output_names must list 1 names"),
    ("A with nan", _with(ACADEMIC, "plant", A=[[-1.0, math.nan], [0.0, -1.0]]), "plant.A[0,1] = nan is not a finite"),
    ("x0 infinite", _with(ACADEMIC, "scenario", x0=[math.inf, 1.0]), "scenario.x0[0] must be a finite number"),
    ("horizon nan", _with(ACADEMIC, "scenario", horizon=math.nan), "scenario.horizon must be a finite number"),
    ("A not Metzler", _with(ACADEMIC, "plant", A=[[-1.0, 3.0], [-0.2, -1.0]]), "plant.A is not Metzler"),
    ("C negative", _with(ACADEMIC, "plant", C=[[1.0, -0.1]]), "plant.C must be non-negative"),
    ("B negative", _with(ACADEMIC, "plant", B=[[1.0], [-2.0]]), "plant.B must be non-negative"),
    ("a number as text", _with(ACADEMIC, "scenario", horizon="10"), "scenario.horizon must be a number, got '10'"),
    ("A of a three-tank model", _with(TANK, "plant", A=[[-1.0]]),
     "a three_tank model computes A from [three_tank]; remove plant.A"),
    ("a tank table without the model", _with(TANK, "plant", model=None),
     "a [three_tank] table is given but plant.model is 'matrix'"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "doc", "message"), CONSTRAINTS, ids=[c[0] for c in CONSTRAINTS])
@pytest.mark.parametrize("command", ["design", "check"])
def test_design_and_check_refuse_what_a_later_command_would(
    tmp_path: Path, capsys, command: str, what: str, doc: dict[str, Any], message: str
) -> None:
    path = _write(tmp_path, doc)
    gain = ["--gain", "0.001,0.002,0"] if "three_tank" in doc else ["--gain", "0.9,0"]
    code, out, err = _cli(capsys, command, str(path), *(LAW if command == "design" else gain))
    assert code == 2 and out == "" and len(err) == 1, err
    assert message in err[0] and "\n" not in err[0] and "Traceback" not in err[0], err


def test_the_edges_of_the_bracket_start_are_accepted() -> None:
    """The guarantee needs xlow0 <= x0 <= xhat0: equality holds it, a hair beyond breaks it."""
    ok = parse_plant(_with(ACADEMIC, "scenario", xhat0=[1.2, 1.8], xlow0=[1.2, 1.8]), "p.toml")
    assert ok.scenario.start_violations() == []
    with pytest.raises(InputError, match="upper estimate starts below"):
        parse_plant(_with(ACADEMIC, "scenario", xhat0=[1.2, np.nextafter(1.8, 0.0)]), "p.toml")
    with pytest.raises(InputError, match="lower estimate starts above"):
        parse_plant(_with(ACADEMIC, "scenario", xlow0=[np.nextafter(1.2, 2.0), 0.0]), "p.toml")


def test_a_design_file_with_a_bracket_that_cannot_start_is_refused(tmp_path: Path, capsys) -> None:
    good = tmp_path / "good.toml"
    save_design(example1(0.3), good)
    raw = tomllib.loads(good.read_text())
    for table, change, message in (
        ("scenario", {"xhat0": [1.0, 2.5]}, "scenario.xhat0[0] = 1 < scenario.x0[0] = 1.2"),
        ("plant", {"name": "a/b"}, "plant.name: invalid plant id 'a/b'"),
        ("plant", {"model": "three_tank", "A": None, "B": None}, "a design file holds the resolved matrix model"),
    ):
        bad = _write(tmp_path, _with(raw, table, **change), "bad.toml")
        code, _, err = _cli(capsys, "simulate", str(bad))
        assert code == 2 and len(err) == 1 and message in err[0], err


def test_without_a_name_the_file_name_must_be_a_plant_id(tmp_path: Path) -> None:
    doc = _with(ACADEMIC, "plant", name=None)
    assert load_plant_file(_write(tmp_path, doc, "line-1.toml")).system.name == "line-1"
    with pytest.raises(InputError, match=r"plant\.name is not given and the file name 'my plant' is not a valid"):
        load_plant_file(_write(tmp_path, doc, "my plant.toml"))


def test_the_short_input_forms_still_load() -> None:
    plant = _with(ACADEMIC, "plant", **_B)
    assert parse_plant(_with(plant, "scenario", input=0.5), "p").scenario.input.values.tolist() == [[0.5]]
    sched = parse_plant(_with(plant, "scenario", input={"times": [0.0, 1.0], "values": [1.0, 2.0]}), "p")
    assert sched.scenario.input.values.tolist() == [[1.0], [2.0]]


_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=4),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
_SLOTS = [(t, k) for t in ("plant", "scenario") for k in (*ACADEMIC[t], "extra")] + [(None, "stray")]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(slot=st.sampled_from(_SLOTS), value=_VALUES)
def test_any_bad_value_anywhere_is_one_line_never_a_pydantic_dump(slot: tuple[str | None, str], value: Any) -> None:
    table, key = slot
    doc = {k: dict(v) for k, v in ACADEMIC.items()}
    node = doc if table is None else doc[table]
    if value is None:
        node.pop(key, None)
    else:
        node[key] = value
    try:
        parse_plant(doc, "p.toml", warn=False)
    except InputError as exc:
        msg = str(exc)
        assert msg.startswith("p.toml: ") and "\n" not in msg
        assert "validation error" not in msg and "pydantic" not in msg and "Input should" not in msg, msg


# -- warnings ----------------------------------------------------------------------------------------


def test_an_output_that_starts_at_zero_warns_of_zeno_with_the_remedy(tmp_path: Path, capsys) -> None:
    path = _write(tmp_path, _with(ACADEMIC, "scenario", x0=[0.0, 1.8]))
    code, _, err = _cli(capsys, "design", str(path), *LAW)
    assert code == 0 and len(err) == 1, err
    assert err[0].startswith("etpo design: warning: output y1 is 0 at the start")
    assert "Zeno" in err[0] and "--abs-threshold 0.002 " in err[0] and "event_law.abs_threshold" in err[0]
    code, _, err = _cli(capsys, "design", str(path), *LAW, "--abs-threshold", "1e-3")
    assert code == 0 and err == []  # the guard is set: no warning
    code, _, err = _cli(capsys, "check", str(path), "--gain", "0.9037,0", *LAW)
    assert code == 0 and len(err) == 1 and err[0].startswith("etpo check: warning: output y1 is 0")
    code, _, err = _cli(capsys, "check", str(path), "--gain", "0.9037,0")
    assert code == 0 and err == []  # no event law given: nothing to warn about


def test_simulate_warns_once_for_a_zero_start_from_the_command_line(tmp_path: Path, capsys) -> None:
    design = tmp_path / "d.toml"
    save_design(example1(0.3), design)
    code, _, err = _cli(capsys, "simulate", str(design), "--json", "--x0", "0,1.8", "--horizon", "1")
    assert code == 0 and len(err) == 1 and "etpo simulate: warning: output y1 is 0 at the start" in err[0]
    code, _, err = _cli(capsys, "simulate", str(design), "--json", "--x0", "0,1.8", "--horizon", "1", "--abs-threshold",
                        "1e-3")  # fmt: skip
    assert code == 0 and err == []


def test_an_output_that_starts_near_zero_warns_too(tmp_path: Path, capsys) -> None:
    """1e-12 is not 0, but the relative band still climbs ~68 times (log 1e12 / log 1.5) to reach 1."""
    path = _write(tmp_path, _with(ACADEMIC, "scenario", x0=[1e-12, 1.8]))
    code, _, err = _cli(capsys, "design", str(path), *LAW)
    assert code == 0 and len(err) == 1 and "output y1 starts at 1e-12, near 0, at the start" in err[0], err
    path = _write(tmp_path, _with(ACADEMIC, "scenario", x0=[0.01, 1.8]))  # 0.5 % of the scale: a few events
    code, _, err = _cli(capsys, "design", str(path), *LAW)
    assert code == 0 and err == []


def test_the_sensor_says_why_its_run_is_not_guaranteed_and_warns_of_zeno(tmp_path: Path) -> None:
    """The service that causes the storm warns too (before it even reaches its router)."""
    from etpo.processes import etpo_argv, free_port

    design = tmp_path / "d.toml"
    save_design(example1(0.3), design)
    argv = [str(design), "--x0", "0,5", "-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}", "--connect-retry", "0"]
    res = subprocess.run(etpo_argv("sensor", *argv), capture_output=True, text=True, timeout=60, check=False)
    err = res.stderr.splitlines()
    assert res.returncode == 2, res.stderr
    assert any(
        "warning: the observer's bracket is not guaranteed for this run" in line
        and "scenario.xhat0[1] = 2.5 < scenario.x0[1] = 5" in line
        for line in err
    ), err
    assert any("warning: output y1 is 0 at the start" in line and "--abs-threshold" in line for line in err), err


def _slow_unseen(horizon: float) -> dict[str, Any]:
    return {
        "plant": {"name": "slow", "A": [[-1.0, 0.0], [0.0, -0.01]], "C": [[1.0, 0.0]]},
        "scenario": {"x0": [1.0, 1.0], "xhat0": [2.0, 2.0], "horizon": horizon},
    }


def test_a_state_no_output_sees_warns_when_its_bracket_cannot_shrink_in_the_run(tmp_path: Path, capsys) -> None:
    path = _write(tmp_path, _slow_unseen(10.0))
    code, _, err = _cli(capsys, "check", str(path), "--gain", "0.5,0")
    assert code == 0 and len(err) == 1, err
    assert "state x2 is seen by no output" in err[0] and "time constant 100 s" in err[0]
    assert "add a row to C" in err[0]
    # Over a horizon long enough for the plant to forget x2's error, the bracket does shrink: no warning.
    code, _, err = _cli(capsys, "check", str(_write(tmp_path, _slow_unseen(1000.0), "long.toml")), "--gain", "0.5,0")
    assert code == 0 and err == []


def test_a_numerically_unobservable_mode_warns_too() -> None:
    # x1 and x2 feed x3 alike: both are seen (structurally), but x1 - x2 is not, and decays at 0.01/s.
    system = PositiveSystem([[-0.01, 0, 0], [0, -0.01, 0], [1, 1, -2]], [[0, 0, 1]], warn=False)
    assert unseen_states(system) == []
    sc = Scenario(np.ones(3), 2 * np.ones(3), np.zeros(3), 10.0, Scenario.parse({}, system).input)
    (line,) = hazard_warnings(system, sc, abs_threshold=0.0)
    assert line.startswith("(A, C) is not observable: its bracket shrinks only with time constant 100 s, longer")
    fast = PositiveSystem([[-1, 0, 0], [0, -1, 0], [1, 1, -2]], [[0, 0, 1]], warn=False)
    assert hazard_warnings(fast, sc, abs_threshold=0.0) == []
    # A mode that does not decay at all (an unseen pure store) never lets its bracket shrink.
    store = PositiveSystem([[-1.0, 0.0], [0.0, 0.0]], [[1.0, 0.0]], warn=False)
    sc2 = Scenario(np.ones(2), 2 * np.ones(2), np.zeros(2), 1e6, Scenario.parse({}, store).input)
    (line,) = hazard_warnings(store, sc2, abs_threshold=0.0)
    assert line.startswith("state x2 is seen by no output") and "never shrinks" in line


@pytest.mark.parametrize("example", ["academic.toml", "three_tank.toml"])
def test_the_shipped_examples_warn_of_nothing(tmp_path: Path, capsys, example: str) -> None:
    out_file = tmp_path / "d.toml"
    law = ["--alpha", "0.5", "--beta", "1.5"]
    code, _, err = _cli(capsys, "design", str(EXAMPLES / example), *law, "-o", str(out_file))
    assert code == 0 and err == []
    gain = ",".join(str(v) for v in load_design(out_file).L[:, 0])
    code, _, err = _cli(capsys, "check", str(EXAMPLES / example), "--gain", gain, *law)
    assert code == 0 and err == []
    code, _, err = _cli(capsys, "simulate", str(out_file), "--json")
    assert code == 0 and err == []


# -- the generated reference -------------------------------------------------------------------------


def test_docs_plant_file_is_generated_from_the_schema() -> None:
    assert DOC.read_text() == markdown_reference(), (
        "docs/plant_file.md is out of date: python -m etpo.shared.schema_doc > docs/plant_file.md"
    )


def test_the_reference_lists_every_key_of_every_table() -> None:
    text = markdown_reference()
    for _, model in (*PLANT_TABLES, *DESIGN_TABLES):
        for name in model.model_fields:
            assert f"| `{name}` |" in text, (model.__name__, name)
    assert "| `horizon` | number | s | `10.0` |" in text
    assert "| `abs_threshold` | number | output unit | `0.0` |" in text
