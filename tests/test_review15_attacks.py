"""Defects found by the hostile review of issue 15 (real data, robust bracket): each test states the
expected behaviour (they were ``xfail(strict=True)`` until fixed on branch fix15), with control cases
that must keep passing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from etpo.cli import main as etpo_main
from etpo.resources import example_plant

RECORD = example_plant("academic.toml").parent / "cascaded_tanks" / "estimation.csv"
ETPO = str(Path(sys.executable).with_name("etpo"))
NINES = b"9" * 400
HUGE_PAYLOADS = [NINES, b'{"t": 0, "y": [%s]}' % NINES, b'{"t": %s, "y": [5]}' % NINES]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([ETPO, *args], capture_output=True, text=True, timeout=120)


def _one_line_error(p: subprocess.CompletedProcess[str]) -> bool:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    return p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr


def _edited_plant(plant: Path, tmp_path: Path, old: str, new: str) -> Path:
    text = plant.read_text()
    assert old in text, old
    out = tmp_path / "edited.toml"
    out.write_text(text.replace(old, new, 1))
    return out


def _uncertainty_line(plant: Path, tmp_path: Path, line: str) -> Path:
    return _edited_plant(plant, tmp_path, "[uncertainty]\n", f"[uncertainty]\n{line}\n")


def _y_max_nan(plant: Path, tmp_path: Path) -> Path:
    text = plant.read_text()
    head, tail = text.split("y_max = [", 1)
    value, rest = tail.split("]", 1)
    assert value.strip().rstrip(",") == "10.0", value
    out = tmp_path / "ymax_nan.toml"
    out.write_text(f"{head}y_max = [nan]{rest}")
    return out


def test_the_unedited_record_replays_guaranteed(tanks: tuple[Path, Path]) -> None:
    """The control case for the tests below: the shipped record replays guaranteed, exit 0."""
    plant, design = tanks
    p = _run("simulate", str(design), "--replay", str(RECORD), "--plant-file", str(plant), "--json")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr


def test_a_negative_input_in_the_record_is_not_a_traceback(tanks: tuple[Path, Path], tmp_path: Path) -> None:
    plant, design = tanks
    rows = RECORD.read_text().splitlines()
    header = rows[0].split(",")
    iu = header.index("u_V")
    cells = rows[11].split(",")
    cells[iu] = "-1.0"
    rows[11] = ",".join(cells)
    rec = tmp_path / "neg_u.csv"
    rec.write_text("\n".join(rows) + "\n")
    p = _run("simulate", str(design), "--replay", str(rec), "--plant-file", str(plant), "--json")
    assert _one_line_error(p) and "'u_V' row 11: input -1 < 0" in p.stderr, (p.returncode, p.stderr[-400:])
    s = _run("sensor", str(design), "--source", "replay", str(rec), "--plant-file", str(plant), "--speed", "0")
    assert _one_line_error(s) and "input -1 < 0" in s.stderr, (s.returncode, s.stderr[-400:])


def test_a_negative_live_input_is_counted_and_skipped(tanks: tuple[Path, Path]) -> None:
    """A live source cannot refuse a stream: the reading with u < 0 is skipped and counted, the rest are used."""
    from etpo.shared.readings import Reading

    _, design = tanks
    rds = [Reading(4.0 * i, np.array([5.0 + 0.8 * i]), np.array([3.0 if i != 2 else -1.0])) for i in range(6)]
    src = _reading_source(design, rds, 100.0)
    list(src)
    assert src.trigger.stats.used == 5 and src.trigger.stats.skipped == {"negative_input": 1}, src.trigger.stats


@pytest.mark.parametrize("v_rel", ["1.0", "1.5"])
def test_a_relative_noise_bound_of_one_or_more_is_a_one_line_error(
    tanks: tuple[Path, Path], tmp_path: Path, v_rel: str
) -> None:
    plant, _ = tanks
    edited = _uncertainty_line(plant, tmp_path, f"v_rel = [{v_rel}]")
    d = _run("design", str(edited), "--alpha", "0.1", "--beta", "1.1", "-o", str(tmp_path / "d.toml"))
    if d.returncode == 0:
        p = _run("simulate", str(tmp_path / "d.toml"), "--replay", str(RECORD), "--plant-file", str(edited))
        assert _one_line_error(p), p.stderr[-400:]
    else:
        assert _one_line_error(d), d.stderr[-400:]


def test_a_nan_sensor_range_is_rejected(tanks: tuple[Path, Path], tmp_path: Path) -> None:
    plant, _ = tanks
    edited = _y_max_nan(plant, tmp_path)
    d = _run("design", str(edited), "--alpha", "0.1", "--beta", "1.1", "-o", str(tmp_path / "d.toml"))
    assert _one_line_error(d), (d.returncode, d.stderr[-400:])


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("0.04360982556286612", "nan"),  # A_hi[1][0]
        ("-0.030326385643284832", "nan"),  # A_lo[0][0]
        ("0.3082351440252632", "nan"),  # w_hi[0]
        ("0.3082351440252632", "inf"),  # w_hi[0]
    ],
    ids=["A_hi-nan", "A_lo-nan", "w_hi-nan", "w_hi-inf"],
)
def test_non_finite_model_or_disturbance_bounds_are_one_line_errors(
    tanks: tuple[Path, Path], tmp_path: Path, old: str, new: str
) -> None:
    plant, _ = tanks
    text = plant.read_text()
    if old not in text:
        pytest.skip(f"the fitted plant file no longer holds {old} (refit changed the numbers)")
    edited = _edited_plant(plant, tmp_path, old, new)
    d = _run("design", str(edited), "--alpha", "0.1", "--beta", "1.1", "-o", str(tmp_path / "d.toml"))
    assert _one_line_error(d), (d.returncode, d.stderr[-400:])


def test_an_infinite_sensor_range_means_no_limit(tanks: tuple[Path, Path], tmp_path: Path) -> None:
    """Control for the NaN tests: ``y_max = inf`` is the documented "no limit" and is accepted."""
    plant, _ = tanks
    text = plant.read_text()
    head, tail = text.split("y_max = [", 1)
    edited = tmp_path / "ymax_inf.toml"
    edited.write_text(f"{head}y_max = [inf]{tail.split(']', 1)[1]}")
    d = _run("design", str(edited), "--alpha", "0.1", "--beta", "1.1", "-o", str(tmp_path / "d.toml"))
    assert d.returncode == 0, d.stderr[-400:]


@pytest.mark.parametrize(
    ("key", "value", "named"),
    [
        ("x_min", [float("nan"), 0.0], "x_min[0]"),
        ("w_lo", [-float("inf"), 0.0], "w_lo[0]"),
        ("v_abs", [float("nan")], "v_abs"),
    ],
)
def test_other_non_finite_bounds_name_their_key(
    tanks: tuple[Path, Path], tmp_path: Path, key: str, value: list, named: str
) -> None:
    import tomllib

    import tomli_w

    plant, _ = tanks
    doc = tomllib.loads(plant.read_text())
    doc["uncertainty"][key] = value
    edited = tmp_path / "edited.toml"
    edited.write_text(tomli_w.dumps(doc))
    d = _run("design", str(edited), "--alpha", "0.1", "--beta", "1.1", "-o", str(tmp_path / "d.toml"))
    assert _one_line_error(d) and named in d.stderr, (d.returncode, d.stderr[-400:])


def _reading_source(design_path: Path, readings: list, horizon: float):
    from etpo.sensor_service.sources import ReadingSource
    from etpo.shared.design_file import load_design

    return ReadingSource(load_design(design_path), readings, horizon=horizon, kind="zenoh")


def test_a_live_source_keeps_going_past_good_readings(tanks: tuple[Path, Path]) -> None:
    """Control for the next test: finite readings inside the horizon are all used."""
    import numpy as np

    from etpo.shared.readings import Reading

    _, design = tanks
    rds = [Reading(4.0 * i, np.array([5.0 + 0.8 * i]), np.array([3.0])) for i in range(6)]
    src = _reading_source(design, rds, 100.0)
    events = list(src)
    assert src.trigger.stats.used == 6 and len(events) >= 2


def test_one_reading_with_an_infinite_time_does_not_end_a_live_source(tanks: tuple[Path, Path]) -> None:
    import numpy as np

    from etpo.shared.readings import Reading

    _, design = tanks
    rds = [Reading(4.0 * i, np.array([5.0 + 0.8 * i]), np.array([3.0])) for i in range(3)]
    rds.append(Reading(float("inf"), np.array([5.0]), np.array([3.0])))
    rds += [Reading(4.0 * i, np.array([5.0 + 0.8 * i]), np.array([3.0])) for i in range(3, 6)]
    src = _reading_source(design, rds, 100.0)
    list(src)
    assert src.trigger.stats.used == 6, src.trigger.stats.to_dict()
    assert sum(src.trigger.stats.skipped.values()) == 1, src.trigger.stats.to_dict()


@pytest.mark.parametrize("payload", HUGE_PAYLOADS, ids=["bare", "in-y", "in-t"])
def test_a_huge_integer_reading_is_malformed_not_a_traceback(payload: bytes) -> None:
    from etpo.sensor_service.live import parse_reading

    parsed = parse_reading(payload)
    assert parsed is None or all(np.isfinite(v) for v in [*(parsed[1]), parsed[0] or 0.0])


def test_a_huge_integer_input_is_malformed_not_a_traceback() -> None:
    from etpo.sensor_service.live import parse_input

    assert parse_input(b"9" * 400) is None


README = Path(__file__).resolve().parent.parent / "README.md"


def test_the_readme_demo_bytes_are_what_the_demo_sends() -> None:
    import json
    import re

    m = re.search(r"payload bytes\s+(\d+) \(([\d.]+) per sample\)", README.read_text())
    assert m, "the README no longer quotes the demo's payload bytes"
    p = _run("demo", "--speed", "0", "--json")
    assert p.returncode == 0, p.stderr[-400:]
    report = json.loads(p.stdout)
    assert (report["payload_bytes"], report["bytes_per_sample"]) == (int(m.group(1)), float(m.group(2)))


def test_simulate_saturates_readings_at_the_declared_sensor_range(tmp_path: Path) -> None:
    import json

    src = example_plant("three_tank_interval.toml").read_text()
    old = "x0_hi = [0.25, 0.20, 0.25]\n"
    assert old in src
    plant = tmp_path / "tt.toml"
    plant.write_text(src.replace(old, old + "sample_period = 5.0\nv_abs = [0.002]\ny_max = [0.19]\n"))
    design = tmp_path / "d.toml"
    assert etpo_main(["design", str(plant), "--alpha", "0.02", "--beta", "1.02", "-o", str(design)]) == 0
    common = ["simulate", str(design), "--plant", "nonlinear", "--monitor", "sampled", "--h", "5"]
    common += ["--noise", "0.002", "--clip-noise", "--json"]
    inside = json.loads(_run(*common).stdout)  # control: the output stays below y_max
    assert inside["guaranteed"] and inside["bracket_held"], inside["guarantee_notes"]
    above = json.loads(_run(*common, "--x0", "0.2,0.199,0.2").stdout)  # true y = 0.199 > y_max, x < x_max
    assert above["bracket_held"], above
    assert above["guaranteed"], (above["failed_assumptions"], above["guarantee_notes"])


def _three_tanks_at_inflow(tmp_path: Path, q: float | None) -> Path:
    src = example_plant("three_tank_interval.toml").read_text()
    old = "horizon = 400.0"
    assert old in src
    plant = tmp_path / "tq.toml"
    plant.write_text(src if q is None else src.replace(old, f"{old}\ninput = [{q}]", 1))
    design = tmp_path / "tqd.toml"
    assert etpo_main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1", "-o", str(design)]) == 0
    return design


def _sensor_summary(design: Path, tmp_path: Path) -> dict:
    import json

    out = tmp_path / "sensor.json"
    p = _run(
        "sensor", str(design), "--no-multicast-scouting", "--plant", "nonlinear", "--speed", "0", "--summary", str(out)
    )
    assert p.returncode == 0, p.stderr[-400:]
    return json.loads(out.read_text())


def test_the_networked_three_tanks_at_the_paper_inflow_are_certified(tmp_path: Path) -> None:
    """Control: at the example's inflow the levels stay in the declared box and the sensor certifies the run."""
    s = _sensor_summary(_three_tanks_at_inflow(tmp_path, None), tmp_path)
    assert s["certified"] and not s["not_certified_because"], s["not_certified_because"]


def test_a_networked_nonlinear_run_that_leaves_the_level_box_is_not_certified(tmp_path: Path) -> None:
    import json

    design = _three_tanks_at_inflow(tmp_path, 7.0e-5)
    offline = json.loads(_run("simulate", str(design), "--plant", "nonlinear", "--json").stdout)
    assert not offline["guaranteed"] and any("x_max" in f["name"] for f in offline["failed_assumptions"])
    s = _sensor_summary(design, tmp_path)
    assert not s["certified"] and any("x_max" in why for why in s["not_certified_because"]), s


def test_a_plant_file_whose_bounds_differ_from_the_design_is_refused(tanks: tuple[Path, Path], tmp_path: Path) -> None:
    plant, design = tanks
    text = plant.read_text()
    old = "0.5407599999999988"
    if old not in text:
        pytest.skip("the fitted noise bound changed (refit)")
    other = tmp_path / "other_noise.toml"
    other.write_text(text.replace(old, "5.0", 1))
    p = _run("simulate", str(design), "--replay", str(RECORD), "--plant-file", str(other), "--json")
    assert _one_line_error(p) and "uncertainty.v_abs differs" in p.stderr, (p.returncode, p.stderr[-300:])
    s = _run("sensor", str(design), "--source", "replay", str(RECORD), "--plant-file", str(other), "--speed", "0")
    assert _one_line_error(s) and "uncertainty.v_abs differs" in s.stderr, (s.returncode, s.stderr[-300:])


def _networked_three_tanks(tmp_path: Path, procs, sensor_design: Path, observer_design: Path) -> tuple[dict, dict]:
    import json

    from service_procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    obs = procs(
        "observer", "observer", str(observer_design), *client, "--summary", str(tmp_path / "o.json"), "--until-end"
    )
    obs.wait_for_line("following ", 30)
    sensor = procs(
        "sensor", "sensor", str(sensor_design), *client, "--plant", "nonlinear", "--speed", "0",
        "--summary", str(tmp_path / "s.json"),
    )  # fmt: skip
    assert sensor.wait(120) == 0, sensor.output
    try:
        refused = obs.wait_for_line("differs from this design", 30)
    except AssertionError:  # the observer ended (its session ended) before refusing anything
        refused = None
    if refused is not None:
        obs.stop()  # the observer refused every sample by id: it waits for its own sensor, stop it
    else:
        assert obs.wait(60) == 0, obs.output
    return json.loads((tmp_path / "s.json").read_text()), json.loads((tmp_path / "o.json").read_text())


@pytest.mark.network
def test_an_observer_never_claims_a_bracket_on_an_input_it_did_not_receive(tmp_path: Path, procs) -> None:
    import numpy as np

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    sensor_design = _three_tanks_at_inflow(tmp_path / "a", 5.0e-5)
    observer_design = _three_tanks_at_inflow(tmp_path / "b", None)
    s, o = _networked_three_tanks(tmp_path, procs, sensor_design, observer_design)
    p = o["plants"]["three_tank_interval"]
    x = np.array(s["final_state"])
    if p.get("final") is None:  # every sample refused by design id (the id hashes the input): nothing claimed
        assert not p.get("guaranteed"), p
        return
    held = bool(np.all(np.array(p["final"]["lower"]) <= x) and np.all(x <= np.array(p["final"]["upper"])))
    assert held or not p["guaranteed"], (p["status"], p["final"], x.tolist())


@pytest.mark.network
def test_the_observer_withdraws_the_guarantee_when_the_sensor_flags_the_level_box(tmp_path: Path, procs) -> None:
    """Real processes: the simulating sensor sends an ``assumption`` sample at the time `etpo simulate`
    reports the truth leaving x_max; the observer's estimates from then on are not guaranteed."""
    import json

    design = _three_tanks_at_inflow(tmp_path, 7.0e-5)
    offline = json.loads(_run("simulate", str(design), "--plant", "nonlinear", "--json").stdout)
    t_exit = min(f["t"] for f in offline["failed_assumptions"] if "x_max" in f["name"])
    s, o = _networked_three_tanks(tmp_path, procs, design, design)
    assert s["by_reason"].get("assumption") == 1, s["by_reason"]
    assert any(f"at t = {t_exit:g} s" in why for why in s["not_certified_because"]), (t_exit, s)
    p = o["plants"]["three_tank_interval"]
    assert not p["guaranteed"] and "assumption" in p["not_guaranteed_because"], p


@pytest.mark.network
def test_the_observer_stays_guaranteed_when_the_levels_stay_in_the_box(tmp_path: Path, procs) -> None:
    """Control for the test above: at the example's inflow no ``assumption`` sample, a guaranteed end."""
    design = _three_tanks_at_inflow(tmp_path, None)
    s, o = _networked_three_tanks(tmp_path, procs, design, design)
    assert "assumption" not in s["by_reason"] and s["certified"], s
    p = o["plants"]["three_tank_interval"]
    assert p["guaranteed"], p


def test_the_observer_end_line_names_the_first_reason() -> None:
    from etpo.observer_service.cli import format_report

    def plant(status: str, why: list[str]) -> dict:
        return {"status": status, "received": {"accepted": 3}, "lost": 0, "gaps": 0, "final": None,
                "not_guaranteed_because": why}  # fmt: skip

    bad = format_report({"plants": {"p": plant("unguaranteed", ["assumption", "late"])}, "following": "k"})
    assert "observer p: unguaranteed: not guaranteed because assumption (+1 more) (accepted 3" in bad, bad
    good = format_report({"plants": {"p": plant("ended", [])}, "following": "k"})
    assert "because" not in good and "observer p: ended (accepted 3" in good, good


def test_the_sensor_text_summary_prints_certified() -> None:
    from etpo.sensor_service.service import SensorSummary

    common = {"plant_id": "p", "design_id": "0" * 16, "session": 1, "policy": "event", "horizon": 1.0}
    ok = SensorSummary(**common, speed=0.0, period=1.0, certified=True).report()
    no = SensorSummary(**common, speed=0.0, period=1.0, certified=False, not_certified_because=["x_max"]).report()
    assert "certified            yes" in ok and "certified            no (x_max)" in no, (ok, no)


def test_the_live_periodic_equivalent_uses_the_declared_sample_period(tmp_path: Path) -> None:
    from etpo.sensor_service.cli import baseline_period
    from etpo.shared.design_file import load_design

    src = example_plant("three_tank_interval.toml").read_text()
    old = "x0_hi = [0.25, 0.20, 0.25]\n"
    plant = tmp_path / "tt.toml"
    plant.write_text(src.replace(old, old + "sample_period = 5.0\n"))
    assert etpo_main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1", "-o", str(tmp_path / "d.toml")]) == 0
    design = load_design(tmp_path / "d.toml")
    assert baseline_period(design, "zenoh", None) == 5.0
    assert baseline_period(design, "zenoh", 2.0) == 2.0 and baseline_period(design, "sim", None) == 1.0
