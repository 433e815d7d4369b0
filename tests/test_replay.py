"""Offline replay (``etpo simulate DESIGN --replay FILE``) and the networked replay it must equal."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from scipy.linalg import expm
from service_procs import ServiceProcess, free_port

from etpo.cli import main as etpo_main
from etpo.design_tool.replay import replay
from etpo.resources import example_plant
from etpo.shared.design_file import load_design
from etpo.shared.errors import InputError
from etpo.shared.observer import BracketObserver, bracket_tolerance
from etpo.shared.plant_file import load_plant_file
from etpo.shared.readings import Reading, record_readings
from etpo.shared.record import RecordColumns, load_record

RECORD = example_plant("academic.toml").parent / "cascaded_tanks" / "estimation.csv"
TANKS = RecordColumns("t_s", ("y_V",), ("u_V",))
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _replay_json(design: Path, plant: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = etpo_main(["simulate", str(design), "--replay", str(RECORD), "--plant-file", str(plant), "--json", *extra])
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_the_record_replays_with_the_documented_report(tanks: tuple[Path, Path], capsys) -> None:
    plant, design = tanks
    code, s = _replay_json(design, plant, capsys)
    assert s["samples"] == 1024 and s["periodic_equivalent"] == 1024
    # The [record] table's input band (1 V) holds the pump input between samples: ~9 % sent.
    assert s["by_reason"]["initial"] == 1 and s["by_reason"]["input"] > 0
    assert 0.05 * 1024 < s["transmissions"] <= 0.1 * 1024
    assert set(s) >= {"samples", "transmissions", "output_coverage", "guaranteed", "failed_assumptions"}
    names = {f["name"] for f in s["failed_assumptions"]}
    assert "saturated_reading" in names and s["saturated"] == 47
    # The robust observer: every reading inside the bracket, guaranteed, and the output bracket as
    # narrow as the band the checks prove (docs/real_data.md: median 2.03 V).
    assert s["output_coverage"] == 1.0 and s["guaranteed"] and code == 0, s
    assert s["not_guaranteed_because"] == [] and names == {"saturated_reading"}
    assert s["output_bracket_width"]["median"] < 2.5
    assert {f["name"] for f in s["unverified_assumptions"]} <= {"state range x_max[0]", "state range x_max[1]"}
    # Every reading counts, sent or not: a zero band sends the input at every one of its changes.
    _, every = _replay_json(design, plant, capsys, "--input-band", "0")
    assert every["transmissions"] > 900 and every["samples"] == 1024


def test_the_plot_shows_the_bracket_over_the_level_and_the_upper_tank(tanks, tmp_path: Path, capsys) -> None:
    plant, design = tanks
    png = tmp_path / "replay.png"
    etpo_main(["simulate", str(design), "--replay", str(RECORD), "--plant-file", str(plant), "--plot", str(png)])
    out = capsys.readouterr().out
    assert png.read_bytes()[:8] == PNG_MAGIC and f"plot written to {png}" in out
    assert "coverage:" in out and "sent:" in out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--output-columns", "level"], "has no column 'level'"),
        (["--time-column", "time"], "has no column 'time'"),
        (["--input-columns", ""], None),  # no input column: the scenario's input; valid
        (["--input-band", "-0.5"], "--input-band must be a finite number >= 0"),
        (["--input-columns", "u_V,y_V"], "the readings carry 2 input(s), the design's plant has 1"),
    ],
)
def test_bad_replay_options_are_one_line_exit_2(tanks, capsys, extra: list[str], message: str | None) -> None:
    plant, design = tanks
    capsys.readouterr()
    code = etpo_main(["simulate", str(design), "--replay", str(RECORD), "--plant-file", str(plant), *extra])
    err = capsys.readouterr().err
    if message is None:
        assert code in (0, 1), err
    else:
        assert code == 2 and message in err and err.count("\n") == 1


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t_s,u_V,y_V\n0,1,2\n8,1,2\n4,1,2\n", "row 3: time 4 does not increase"),
        ("t_s,u_V,y_V\n0,1,2\nnan,1,2\n", "row 2: time is not finite"),
        ("u_V,y_V\n1,2\n1,2\n", "has no column 't_s'"),
        ("t_s,u_V,y_V\n0,1,2\n4,1,nan\n", "column 'y_V' row 2: value is not finite"),
        ("t_s,u_V,y_V\n0,1,0.5\n4,1,0.5\n", "the prior box or the noise bound contradicts the data"),
        ("t_s,u_V,y_V\n0,1,14\n4,1,14\n", "y[0] = 14 is outside the sensor's declared range [-inf, 10]"),
    ],
)
def test_a_bad_record_file_is_one_line_exit_2(tanks, tmp_path: Path, capsys, text: str, message: str) -> None:
    _, design = tanks
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    code = etpo_main(["simulate", str(design), "--replay", str(bad), "--input-columns", "u_V"])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1


# -- the bracket on exact readings of a known plant: held, and broken when the input is withheld --------------


@pytest.fixture(scope="module")
def known_plant(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("known")
    plant = d / "known.toml"
    plant.write_text(
        "[plant]\nname = 'known'\nA = [[-0.5, 0.0], [0.8, -1.0]]\nB = [[1.0], [0.0]]\nC = [[0.0, 1.0]]\n"
        "[scenario]\nx0 = [1.0, 0.5]\nhorizon = 20.0\ninput = [0.5]\n"
        "[uncertainty]\nx0_lo = [0.0, 0.0]\nx0_hi = [3.0, 3.0]\n"
    )
    out = d / "design.toml"
    assert etpo_main(["design", str(plant), "--alpha", "0.1", "--beta", "1.1", "-o", str(out)]) == 0
    return plant, out


def _exact_readings(h: float, horizon: float) -> tuple[list[Reading], np.ndarray]:
    """Exact readings of the known plant (x0 inside the prior box) under an input stepping at t = 4 and 11."""
    A = np.array([[-0.5, 0.0], [0.8, -1.0]])
    B = np.array([[1.0], [0.0]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A, B
    step = expm(M * h)
    x = np.array([1.0, 0.5])
    readings, states = [], []
    k_end = round(horizon / h)
    for k in range(k_end + 1):
        t = k * h
        u = 0.5 if t < 4.0 else (2.0 if t < 11.0 else 0.2)
        readings.append(Reading(t, np.array([x[1]]), np.array([u])))
        states.append(x.copy())
        x = step[:2, :2] @ x + step[:2, 2] * u
    return readings, np.array(states)


def test_exact_readings_of_a_known_plant_keep_the_bracket(known_plant) -> None:
    """Guarantee case: every input change is sent, the readings are the true output. The bracket
    holds at every reading up to the sampled monitor's margin (the output may leave the band for
    less than one reading period; the robust observer's sampled margin makes this exact)."""
    _, design_path = known_plant
    design = load_design(design_path)
    readings, X = _exact_readings(1e-3, 20.0)
    res = replay(design, readings, period=1e-3)
    assert res.output_coverage == 1.0
    assert res.stats.sent["input"] == 2 and len(res.events) < 0.01 * len(readings)
    tol = bracket_tolerance(X, axis=1)[:, None]
    assert np.all(res.lower <= X + tol) and np.all(res.upper + tol >= X)


def test_an_input_withheld_by_a_wide_band_breaks_the_bracket(known_plant) -> None:
    """The case that must break: with a band wider than the input's steps, the observer holds the
    first input while the plant gets another; the replay shows it in the coverage, never hides it."""
    _, design_path = known_plant
    design = load_design(design_path)
    readings, X = _exact_readings(1e-2, 20.0)
    res = replay(design, readings, period=1e-2, input_band=5.0)
    assert "input" not in res.stats.sent
    assert res.output_coverage < 1.0 and not res.guaranteed
    assert any(f["name"] == "output_coverage" for f in res.failed_assumptions())
    assert np.any(res.upper + 1e-3 < X) or np.any(res.lower - 1e-3 > X)


def test_readings_without_an_input_say_the_scenario_s_was_assumed(known_plant) -> None:
    design = load_design(known_plant[1])
    readings = [Reading(r.t, r.y) for r in _exact_readings(1e-2, 20.0)[0]]
    res = replay(design, readings, period=1e-2)
    assert not res.guaranteed and any("scenario input" in note for note in res.notes)


def test_readings_with_the_wrong_input_count_are_refused(known_plant) -> None:
    design = load_design(known_plant[1])
    with pytest.raises(InputError, match="the readings carry 2 input"):
        replay(design, [Reading(0.0, np.array([1.0]), np.array([1.0, 2.0]))], period=1.0)


# -- the networked replay equals the offline one -----------------------------------------------------------


@pytest.mark.network
def test_the_networked_replay_equals_the_offline_replay(
    tanks, tmp_path: Path, procs: Callable[..., ServiceProcess]
) -> None:
    plant, design_path = tanks
    design = load_design(design_path)
    pf = load_plant_file(plant, warn=False)
    rec = load_record(RECORD, TANKS)
    offline = replay(design, list(record_readings(rec)), period=rec.period, uncertainty=pf.uncertainty, input_band=1.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    obs = procs(
        "observer", "observer", str(design_path), *client, "--summary", str(tmp_path / "obs.json"), "--until-end"
    )
    obs.wait_for_line("following ", 30)
    sensor = procs(
        "sensor", "sensor", str(design_path), *client, "--source", "replay", str(RECORD), "--plant-file", str(plant),
        "--speed", "0", "--summary", str(tmp_path / "sensor.json"),
    )  # fmt: skip
    assert sensor.wait(120) == 0, sensor.output
    sent = json.loads((tmp_path / "sensor.json").read_text())
    assert sent["samples_sent"] == len(offline.events)
    assert obs.wait(60) == 0, obs.output
    plant_summary = json.loads((tmp_path / "obs.json").read_text())["plants"]["tanks"]
    assert plant_summary["received"]["accepted"] == len(offline.events)
    final = plant_summary["final"]
    assert final["t"] == pytest.approx(offline.t[-1], abs=1e-12)
    np.testing.assert_allclose(final["upper"], offline.upper[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(final["lower"], offline.lower[-1], rtol=0, atol=1e-9)


@pytest.mark.network
def test_the_sensor_replays_the_record_at_its_speed_with_the_offline_samples_and_their_inputs(
    tanks, tmp_path: Path, procs: Callable[..., ServiceProcess]
) -> None:
    """``etpo sensor --source replay`` publishes exactly the offline replay's events, each with the
    input it was read with (wire version 2's ``u``), and counts the readings in its summary."""
    import argparse
    import threading

    from etpo.shared.wire import decode_sample
    from etpo.shared.zenoh_session import config_from_args, open_session

    plant, design_path = tanks
    design = load_design(design_path)
    rec = load_record(RECORD, TANKS)
    offline = replay(design, list(record_readings(rec)), period=rec.period, input_band=1.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
    got: list[bytes] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:  # a Zenoh thread
        with lock:
            got.append(sample.payload.to_bytes())

    session = open_session(config_from_args(flags), "test session")
    try:
        sub = session.declare_subscriber("etpo/tanks/y", on_sample)
        summary = tmp_path / "sensor.json"
        sensor = procs(
            "sensor", "sensor", str(design_path), "-m", "client", "-e", endpoint, "--no-multicast-scouting",
            "--source", "replay", str(RECORD), "--plant-file", str(plant), "--speed", "2000", "--summary", str(summary),
        )  # fmt: skip
        assert sensor.wait(120) == 0, sensor.output
        sub.undeclare()
    finally:
        session.close()
    s = json.loads(summary.read_text())
    assert s["samples_sent"] == len(offline.events) and s["periodic_equivalent"] == 1024
    assert s["wall_seconds"] >= 4092 / 2000 and s["speed"] == 2000  # played at --speed: 2 plant ks per wall s
    assert s["readings"]["readings"] == 1024 and s["readings"]["skipped"] == {}
    decoded = [decode_sample(p, design_id=design.design_id, n_outputs=1, n_inputs=1).event for p in got]
    assert [(e.seq, e.t, e.reason, e.y.tolist(), e.u.tolist()) for e in decoded] == [
        (e.seq, e.t, e.reason, e.y.tolist(), e.u.tolist()) for e in offline.events
    ]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--replay", "{rec}", "--monitor", "sampled"], "--monitor is for the simulator"),
        (["--replay", "{rec}", "--horizon", "5"], "--horizon is for the simulator"),
        (["--replay", "{rec}", "--policy", "periodic"], "--policy is for the simulator"),
        (["--plant-file", "{plant}"], "--plant-file is for a record: it needs --replay FILE"),
        (["--input-band", "1"], "--input-band is for a record: it needs --replay FILE"),
    ],
)
def test_simulator_and_record_flags_do_not_mix(tanks, capsys, args: list[str], message: str) -> None:
    plant, design = tanks
    code = etpo_main(["simulate", str(design), *[a.format(rec=RECORD, plant=plant) for a in args]])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("[record]\ncolumns = ['y_V']\n", "record.columns"),
        ("[record]\ninput_band = -1.0\n", "record.input_band"),
        ("[record]\noutputs = 'y_V'\n", "record.outputs"),
    ],
)
def test_a_bad_record_table_is_one_line_exit_2(tanks, tmp_path: Path, capsys, table: str, message: str) -> None:
    plant, design = tanks
    doc = tomllib.loads(plant.read_text())
    del doc["record"]
    bad = tmp_path / "bad_plant.toml"
    bad.write_text(tomli_w.dumps(doc) + table)
    code = etpo_main(["simulate", str(design), "--replay", str(RECORD), "--plant-file", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1, err


def test_the_record_table_maps_the_columns_without_flags(tanks, tmp_path: Path, capsys) -> None:
    """A record with other column names: the [record] table maps them, and a flag wins over it."""
    plant, design = tanks
    rec = load_record(RECORD, TANKS)
    other = tmp_path / "renamed.csv"
    other.write_text(
        "time,pump,level\n" + "".join(f"{t},{u},{y}\n" for t, u, y in zip(rec.t, rec.u[:, 0], rec.y[:, 0], strict=True))
    )
    doc = tomllib.loads(plant.read_text())
    doc["record"] = {"time": "time", "outputs": ["level"], "inputs": ["pump"], "input_band": 1.0}
    mapped = tmp_path / "mapped.toml"
    mapped.write_text(tomli_w.dumps(doc))
    _, reference = _replay_json(design, plant, capsys)
    capsys.readouterr()
    etpo_main(["simulate", str(design), "--replay", str(other), "--plant-file", str(mapped), "--json"])
    got = json.loads(capsys.readouterr().out)
    assert (got["transmissions"], got["final"]) == (reference["transmissions"], reference["final"])
    code = etpo_main(
        ["simulate", str(design), "--replay", str(other), "--plant-file", str(mapped), "--time-column", "t"]
    )
    assert code == 2 and "has no column 't'" in capsys.readouterr().err


def test_a_parquet_record_replays_as_its_csv(tanks, tmp_path: Path, capsys) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    plant, design = tanks
    rec = load_record(RECORD, TANKS)
    pq.write_table(pa.table({"t_s": rec.t, "u_V": rec.u[:, 0], "y_V": rec.y[:, 0]}), tmp_path / "r.parquet")
    _, reference = _replay_json(design, plant, capsys)
    code = etpo_main(
        ["simulate", str(design), "--replay", str(tmp_path / "r.parquet"), "--plant-file", str(plant), "--json"]
    )
    got = json.loads(capsys.readouterr().out)
    assert code == (0 if reference["guaranteed"] else 1)
    assert (got["transmissions"], got["output_coverage"], got["final"]) == (
        reference["transmissions"], reference["output_coverage"], reference["final"],
    )  # fmt: skip


# -- the observer service's honest status on a replay -----------------------------------------------------


def _served_replay(
    record: Path, plant: Path, design_path: Path, tmp_path: Path, procs: Callable[..., ServiceProcess]
) -> tuple[dict, list]:
    """Router, ``etpo observer`` and ``etpo sensor --source replay record`` as processes: the observer's
    plant summary and every estimate it published (decoded, in arrival order)."""
    import argparse
    import threading

    from etpo.shared.wire import decode_estimate
    from etpo.shared.zenoh_session import config_from_args, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
    got: list = []
    lock = threading.Lock()

    def on_estimate(sample) -> None:  # a Zenoh thread
        with lock:
            got.append(decode_estimate(sample.payload.to_bytes(), n_states=2))

    session = open_session(config_from_args(flags), "test session")
    try:
        sub = session.declare_subscriber("etpo/tanks/estimate", on_estimate)
        obs = procs(
            "observer", "observer", str(design_path), *client, "--summary", str(tmp_path / "obs.json"), "--until-end"
        )
        obs.wait_for_line("following ", 30)
        sensor = procs(
            "sensor", "sensor", str(design_path), *client, "--source", "replay", str(record), "--plant-file",
            str(plant), "--speed", "0",
        )  # fmt: skip
        assert sensor.wait(120) == 0, sensor.output
        assert obs.wait(60) == 0, obs.output
        sub.undeclare()
    finally:
        session.close()
    with lock:
        return json.loads((tmp_path / "obs.json").read_text())["plants"]["tanks"], list(got)


@pytest.mark.network
@pytest.mark.parametrize("edited", [False, True], ids=["clean", "reading-beyond-the-sensor-range"])
def test_the_observer_service_withdraws_the_guarantee_when_a_reading_contradicts_the_bounds(
    tanks, tmp_path: Path, procs: Callable[..., ServiceProcess], edited: bool
) -> None:
    """The clean record stays guaranteed through the services; with one reading (t = 200 s) edited to
    12 V, above the sensor's declared range (10 V), every estimate from then on is unguaranteed and
    the summary names the assumption and its time. The offline replay says the same."""
    from etpo.shared.wire import EstimateStatus

    plant, design_path = tanks
    record = RECORD
    if edited:
        lines = RECORD.read_text().splitlines()
        head = lines[0].split(",")
        row = lines[1 + 50].split(",")  # t = 200 s
        assert float(row[head.index("t_s")]) == 200.0
        row[head.index("y_V")] = "12"
        lines[1 + 50] = ",".join(row)
        record = tmp_path / "edited.csv"
        record.write_text("\n".join(lines) + "\n")
    summary, estimates = _served_replay(record, plant, design_path, tmp_path, procs)
    why = "assumption: sensor range y_max[0] at t=200"
    offline = replay(
        load_design(design_path), list(record_readings(load_record(record, TANKS))), period=4.0,
        uncertainty=load_plant_file(plant, warn=False).uncertainty, input_band=1.0,
    )  # fmt: skip
    assert estimates and summary["ended"]
    if not edited:
        assert summary["guaranteed"] and summary["not_guaranteed_because"] == [], summary["not_guaranteed_because"]
        # (WAITING before the first sample, GAP while the fast replay's samples are reordered: transport, not bounds.)
        assert EstimateStatus.UNGUARANTEED not in {e.status for e in estimates}
        assert summary["status"] == "ended"  # (the last estimate's arrival is not waited for)
        assert offline.guaranteed
        return
    assert not summary["guaranteed"] and summary["status"] == "unguaranteed"
    # The bad reading first (sensor range), then the next one, which the bracket cut by it excludes.
    assert summary["not_guaranteed_because"] == [why, "assumption: noise, disturbance or model bound at t=204"]
    before = [e for e in estimates if e.t < 200.0]
    after = [e for e in estimates if e.t >= 200.0]
    assert before and EstimateStatus.UNGUARANTEED not in {e.status for e in before}
    assert after and {e.status for e in after} <= {EstimateStatus.UNGUARANTEED, EstimateStatus.GAP}
    assert EstimateStatus.UNGUARANTEED in {e.status for e in after}
    assert not offline.guaranteed
    assert {"name": "sensor range y_max[0]", "t": 200.0} in [
        {k: f[k] for k in ("name", "t")} for f in offline.failed_assumptions()
    ]


@pytest.mark.parametrize(
    ("times", "note"),
    [
        ([0.0, 4.0, 8.0, 12.0], None),
        ([0.0, 4.0, 12.0], "readings up to 8 s apart, the design's sampled margin covers gaps of 4 s"),
        ([0.0, 2.0, 6.0, 8.0], "no reading at t = 4 s: the design assumes a check at every multiple of 4 s"),
    ],
)
def test_readings_off_the_design_s_check_grid_are_not_guaranteed(tanks, times: list[float], note: str | None) -> None:
    """The observer cuts at every multiple of sample_period (4 s): each must be a reading, and no gap
    may exceed it; the replay says which does not hold."""
    design = load_design(tanks[1])
    readings = [Reading(t, np.array([5.0]), np.array([2.0])) for t in times]
    res = replay(design, readings, period=4.0)
    assert res.notes == ([] if note is None else [note])
    assert res.guaranteed == (note is None)


def test_an_input_band_wider_than_the_fitted_one_is_not_covered(tanks, capsys) -> None:
    """The design's disturbance bound covers a held input up to its [uncertainty] input_band (1 V, from
    etpo fit): a narrower band is covered, a wider one is named and not guaranteed."""
    plant, design = tanks
    code, narrow = _replay_json(design, plant, capsys, "--input-band", "0.5")
    assert code == 0 and narrow["guaranteed"] and narrow["not_guaranteed_because"] == []
    code, wide = _replay_json(design, plant, capsys, "--input-band", "2")
    assert code == 1 and not wide["guaranteed"]
    assert wide["not_guaranteed_because"] == [
        "the input is held up to 2 off, the design's disturbance bound covers 1 (etpo fit --input-band; "
        "etpo tune --replay re-declares it)"
    ]


def test_the_robust_bracket_between_checks_stays_non_negative(tanks) -> None:
    """The tanks' disturbance bound is negative below (w_lo < 0): between two checks the lower half
    may fall under 0, which x >= 0 excludes; every estimate, also between checks, is clipped there."""
    design = load_design(tanks[1])
    rec = load_record(RECORD, TANKS)
    res = replay(design, list(record_readings(rec)), period=rec.period, input_band=1.0)
    obs = BracketObserver(design)
    lows = []
    for i, ev in enumerate(res.events):
        obs.apply(ev.t, ev.y, ev.u)
        t_next = res.events[i + 1].t if i + 1 < len(res.events) else res.t[-1]
        lows += [obs.estimate(t).lower for t in np.linspace(ev.t, t_next, 7)[1:-1]]
    assert np.min(lows) == 0.0  # reached (the bound is active) and never passed


@pytest.mark.parametrize(
    ("law", "most_sent", "widest_median"),
    [
        (["--law", "absolute", "--abs-threshold", "1"], 0.1, 5.0),
        (["--law", "mixed", "--abs-threshold", "0.5", "--rel", "0.15"], 0.1, 5.0),
        (["--law", "predictive", "--abs-threshold", "1"], 0.2, 5.0),  # the model predictor: 142 sends, not 1014
        (["--law", "periodic", "--period", "40"], 0.11, None),
    ],
    ids=["absolute", "mixed", "predictive", "periodic"],
)
def test_every_law_replays_the_record_guaranteed_and_names_itself(
    tanks, capsys, law: list[str], most_sent: float, widest_median: float | None
) -> None:
    """Each law through the one trigger and the check-time cuts: coverage 1, guaranteed; a law with a band
    keeps the output bracket near its band (cut at every silent check), periodic (no band) is not cut."""
    plant, design = tanks
    code, s = _replay_json(design, plant, capsys, *law)
    assert code == 0 and s["output_coverage"] == 1.0 and s["guaranteed"], s
    assert s["law"]["kind"] == law[1] and s["transmissions"] <= most_sent * 1024
    median = s["output_bracket_width"]["median"]
    assert median < widest_median if widest_median is not None else median > 10.0
    etpo_main(["simulate", str(design), "--replay", str(RECORD), "--plant-file", str(plant), *law])
    assert f"law:      {s['law']['summary']}" in capsys.readouterr().out
