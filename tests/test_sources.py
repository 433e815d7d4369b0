"""Measurement sources and the event law on readings (shared/readings.py, sensor_service/sources.py, live parsing)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from etpo.cli import main as etpo_main
from etpo.demo import example_design
from etpo.resources import example_plant
from etpo.sensor_service.live import parse_input, parse_reading, validate_key
from etpo.sensor_service.sources import ReadingSource
from etpo.shared.design_file import save_design
from etpo.shared.errors import InputError
from etpo.shared.event_law import REASON_NAMES, TRIGGER_INPUT, band
from etpo.shared.keys import PlantKeys
from etpo.shared.readings import Reading, ReadingTrigger, record_readings, simulated_readings
from etpo.shared.record import Record, RecordColumns, load_record
from etpo.shared.sensor_core import SampleSource

RECORD = example_plant("academic.toml").parent / "cascaded_tanks" / "estimation.csv"
TANKS = RecordColumns("t_s", ("y_V",), ("u_V",))


@dataclass(frozen=True)
class Law:
    alpha: float = 0.1
    beta: float = 1.1
    abs_threshold: float = 0.0
    rule: str = "positive"
    min_inter_event: float = 0.0


def _r(t: float, y: float | list[float], u: list[float] | None = None) -> Reading:
    return Reading(t, np.atleast_1d(np.array(y, dtype=float)), None if u is None else np.array(u, dtype=float))


def _reasons(trigger: ReadingTrigger, readings: list[Reading]) -> list[tuple[float, str]]:
    return [(ev.t, ev.reason_name) for ev in trigger.events(readings)]


def test_input_is_a_trigger_reason() -> None:
    assert REASON_NAMES[TRIGGER_INPUT] == "input"
    assert sorted(REASON_NAMES) == list(range(len(REASON_NAMES)))  # the wire's batch check needs 0..N


def test_the_first_reading_is_sent_then_only_band_crossings() -> None:
    trig = ReadingTrigger(Law(), 1, 0)
    ys = [1.0, 1.05, 0.95, 1.2, 1.25, 1.0]  # band of 1.0: [0.909, 1.1]; of 1.2: [1.091, 1.32]
    got = _reasons(trig, [_r(float(k), y) for k, y in enumerate(ys)])
    assert got == [(0.0, "initial"), (3.0, "upper"), (5.0, "lower")]
    assert trig.stats.transmissions == 3 and trig.stats.used == 6


def test_the_band_is_the_last_sent_reading_s_not_the_last_reading_s() -> None:
    # A slow drift: each step is inside the previous reading's band, but not inside the sent one's.
    trig = ReadingTrigger(Law(), 1, 0)
    ys = [1.0 * 1.04**k for k in range(6)]
    got = _reasons(trig, [_r(float(k), y) for k, y in enumerate(ys)])
    _, hi = band(Law(), np.array([1.0]))
    first_out = next(k for k, y in enumerate(ys) if y > hi[0])
    assert got == [(0.0, "initial"), (float(first_out), "upper")]


def test_a_changed_input_is_sent_even_inside_the_band_and_carried() -> None:
    trig = ReadingTrigger(Law(), 1, 1)
    events = list(trig.events([_r(0, 1.0, [2.0]), _r(1, 1.0, [2.0]), _r(2, 1.0, [2.5]), _r(3, 1.0, [2.5])]))
    assert [(ev.t, ev.reason_name) for ev in events] == [(0.0, "initial"), (2.0, "input")]
    assert events[1].u.tolist() == [2.5] and events[1].output == -1


def test_an_input_band_sends_only_moves_beyond_it() -> None:
    readings = [_r(k, 1.0, [2.0 + 0.1 * k]) for k in range(8)]
    assert len(list(ReadingTrigger(Law(), 1, 1, input_band=0.0).events(readings))) == 8
    got = _reasons(ReadingTrigger(Law(), 1, 1, input_band=0.25), readings)
    assert got == [(0.0, "initial"), (3.0, "input"), (6.0, "input")]
    with pytest.raises(ValueError, match="input_band"):
        ReadingTrigger(Law(), 1, 1, input_band=-1.0)


def test_the_minimum_inter_event_time_defers_a_crossing_as_late() -> None:
    trig = ReadingTrigger(Law(min_inter_event=2.5), 1, 0)
    # A crossing at t = 1 (held back), back inside at 2, the dead time ends at 2.5: "late" at t = 3.
    got = _reasons(trig, [_r(0, 1.0), _r(1, 1.5), _r(2, 1.0), _r(3, 1.0), _r(4, 1.0)])
    assert got == [(0.0, "initial"), (3.0, "late")]


@pytest.mark.parametrize(
    ("reading", "reason"),
    [
        (_r(5, math.nan), "nonfinite"),
        (_r(math.inf, 1.0), "nonfinite"),
        (_r(5, [1.0, 2.0]), "outputs"),
        (_r(5, 1.0, [1.0, 2.0]), "inputs"),
        (_r(5, 1.0, [math.nan]), "nonfinite"),
        (_r(0.5, 1.0), "backwards"),
        (_r(1.0, 1.0), "backwards"),  # equal times: not increasing
    ],
)
def test_a_bad_live_reading_is_counted_and_skipped_never_fatal(reading: Reading, reason: str) -> None:
    trig = ReadingTrigger(Law(), 1, 1)
    assert trig.offer(_r(1.0, 1.0, [1.0])) is not None
    assert trig.offer(reading) is None
    assert dict(trig.stats.skipped) == {reason: 1}
    assert trig.stats.first_skipped_at[reason] == reading.t or math.isnan(reading.t)
    # The stream goes on: the next good reading is judged against the last sent one.
    ev = trig.offer(_r(7.0, 2.0, [1.0]))
    assert ev is not None and ev.reason_name == "upper" and ev.seq == 1


def test_a_negative_reading_is_clipped_to_zero_and_counted() -> None:
    trig = ReadingTrigger(Law(abs_threshold=0.01), 1, 0)
    ev = trig.offer(_r(0.0, -0.003))
    assert ev is not None and ev.y.tolist() == [0.0] and trig.stats.clipped == 1


def test_record_readings_start_at_zero_and_carry_the_inputs() -> None:
    rec = load_record(RECORD, TANKS)
    readings = list(record_readings(rec))
    assert len(readings) == 1024 and readings[0].t == 0.0 and readings[-1].t == 4092.0
    assert readings[3].u.tolist() == [3.2097] and readings[3].y.tolist() == [5.2142]
    shifted = Record(rec.t + 100.0, rec.y, np.zeros((1024, 0)), RecordColumns("t_s", ("y_V",)), "shifted")
    again = list(record_readings(shifted))
    assert again[0].t == 0.0 and again[1].t == 4.0 and again[0].u is None


def test_the_law_on_simulated_readings_is_the_sampled_monitor_s() -> None:
    """The same law, two implementations: on the simulator's grid, ReadingTrigger sends exactly the
    readings SampleSource's (vectorised) sampled monitor sends."""
    design = example_design("academic")
    h = 1e-2
    src = SampleSource(design, monitor="sampled", h=h)
    reference = [(round(ev.t / h), ev.reason_name, ev.y.tolist()) for ev in src]
    trig = ReadingTrigger(design.law, design.system.r, design.system.m)
    mine = [
        (round(ev.t / h), ev.reason_name, ev.y.tolist()) for ev in trig.events(simulated_readings(src.trajectory(h)))
    ]
    assert len(reference) > 5
    assert [(k, r) for k, r, _ in mine] == [(k, r) for k, r, _ in reference]
    np.testing.assert_allclose([y for *_, y in mine], [y for *_, y in reference], rtol=1e-12, atol=0)


def test_a_reading_source_stops_at_its_horizon_and_counts(caplog: pytest.LogCaptureFixture) -> None:
    design = example_design("academic")
    readings = [_r(0.0, 1.0), _r(1.0, math.nan), _r(2.0, 3.0), _r(3.0, 1.0), _r(20.0, 5.0)]
    src = ReadingSource(design, readings, horizon=10.0, extra_counts=lambda: {"malformed": 2})
    with caplog.at_level(logging.WARNING, logger="etpo.sensor"):
        events = list(src)
    assert [ev.t for ev in events] == [0.0, 2.0, 3.0]  # t = 20 is past the horizon
    counts = src.reading_counts()
    assert counts["skipped"] == {"nonfinite": 1, "malformed": 2} and counts["readings"] == 4
    assert "bad reading (nonfinite) at t = 1 s" in caplog.text
    assert src.state_at(3.0).size == 0 and src.guarantee_notes()


@pytest.mark.parametrize(
    ("payload", "parsed"),
    [
        (b"5.25", (None, [5.25])),
        (b"[1, 2.5]", (None, [1.0, 2.5])),
        (b'{"t": 12.5, "y": [3.0]}', (12.5, [3.0])),
        (b'{"y": 3}', (None, [3.0])),
        (b"NaN", (None, [math.nan])),  # parsed: the trigger counts it as nonfinite
        (b"", None),
        (b"\xff\xfe", None),
        (b'"5"', None),
        (b"true", None),
        (b"[]", None),
        (b'{"t": "x", "y": [1]}', None),
        (b'{"t": 1.0}', None),
        (b"[1, [2]]", None),
    ],
)
def test_live_payloads_parse_or_are_refused(payload: bytes, parsed: tuple | None) -> None:
    got = parse_reading(payload)
    if parsed is None or got is None:
        assert got == parsed
    else:
        assert got[0] == parsed[0] and np.array_equal(got[1], parsed[1], equal_nan=True)


def test_live_inputs_parse_or_are_refused() -> None:
    assert parse_input(b"2.5") == [2.5] and parse_input(b"[1, 2]") == [1.0, 2.0]
    assert parse_input(b"{") is None and parse_input(b'{"u": 1}') is None


def test_raw_keys_are_documented_and_never_match_the_sample_pattern() -> None:
    import zenoh

    keys = PlantKeys.for_plant("tanks")
    assert (keys.raw_readings, keys.raw_input) == ("etpo/tanks/raw/y", "etpo/tanks/raw/u")
    pattern = zenoh.KeyExpr(PlantKeys.for_pattern("etpo/*/y").samples)
    assert not pattern.intersects(zenoh.KeyExpr(keys.raw_readings))
    import etpo.shared.keys as mod

    assert "etpo/<plant-id>/raw/y" in mod.__doc__ and "etpo/<plant-id>/raw/u" in mod.__doc__
    assert validate_key("a/b/*", "--x") == "a/b/*"
    with pytest.raises(InputError, match="--input-key: 'a//b' is not a valid Zenoh key expression"):
        validate_key("a//b", "--input-key")


# -- the sensor's command line: bad sources and records are one line, exit 2, before any network -------


@pytest.fixture(scope="module")
def academic_path(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("d") / "academic.toml"
    save_design(example_design("academic"), path)
    return str(path)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--source", "file"], "--source must be one of sim, replay, zenoh, got 'file'"),
        (["--source", "replay"], "--source replay needs the record"),
        (["--source", "sim", "x"], "--source sim takes no argument"),
        (["--source", "replay", "a.csv", "b.csv"], "--source replay takes one argument"),
        (["--source", "replay", "{missing}"], "does not exist"),
        (["--source", "replay", "{bad_time}"], "row 3: time 4 does not increase"),
        (["--source", "replay", "{nan_time}"], "row 2: time is not finite"),
        (["--source", "replay", "{ok}", "--output-columns", "level"], "has no column 'level'"),
        (["--source", "replay", "{ok}", "--input-columns", "u_V"], "the record has 1 input column(s)"),
        (["--source", "replay", "{ok}", "--input-band", "-1"], "--input-band must be a finite number >= 0"),
        (["--source", "zenoh", "a//b"], "'a//b' is not a valid Zenoh key expression"),
        (["--source", "replay", "{ok}", "--plants", "2"], "runs one measured plant"),
    ],
)
def test_bad_sources_and_records_are_one_line_exit_2(
    academic_path: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    files = {
        "missing": tmp_path / "missing.csv",
        "bad_time": tmp_path / "bad_time.csv",
        "nan_time": tmp_path / "nan_time.csv",
        "ok": tmp_path / "ok.csv",
    }
    files["bad_time"].write_text("t_s,u_V,y_V\n0,1,2\n4,1,2\n4,1,2\n")
    files["nan_time"].write_text("t_s,u_V,y_V\n0,1,2\nnan,1,2\n")
    files["ok"].write_text("t_s,u_V,y_V\n0,1,2\n4,1,2.1\n")
    args = [a.format(**{k: str(v) for k, v in files.items()}) for a in extra]
    # An unreachable router: every error must come before the session is opened.
    code = etpo_main(
        ["sensor", academic_path, "-m", "client", "-e", "tcp/127.0.0.1:1", "--no-multicast-scouting", *args]
    )
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err and err.count("\n") == 1


@pytest.mark.network
def test_live_readings_from_zenoh_count_what_they_drop_and_start_at_zero() -> None:
    """One in-process session (it receives its own puts): readings, the held input, bad payloads."""
    import json
    import threading
    import time

    import zenoh

    from etpo.sensor_service.live import ZenohReadings

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("timestamping/enabled", "true")
    done = threading.Event()
    with zenoh.open(conf) as session:
        live = ZenohReadings(session, "dev/level", input_key="dev/pump", stopped=done.is_set)
        try:
            session.put("dev/level", json.dumps({"t": 99.0, "y": [1.0]}))  # before any input: dropped
            time.sleep(0.2)
            session.put("dev/pump", "2.5")
            time.sleep(0.2)
            for t, y in ((100.0, 1.0), (104.0, 1.5)):
                session.put("dev/level", json.dumps({"t": t, "y": [y]}))
            session.put("dev/level", b"not json")
            time.sleep(0.2)  # two keys are two streams: an input is held from when it arrives
            session.put("dev/pump", "[3.0]")
            time.sleep(0.2)
            session.put("dev/level", "2.0")  # no time field: the Zenoh timestamp (timestamping enabled)
            time.sleep(0.2)
            done.set()
            readings = list(live)
        finally:
            live.close()
    assert [(r.t, r.y.tolist(), r.u.tolist()) for r in readings[:2]] == [(0.0, [1.0], [2.5]), (4.0, [1.5], [2.5])]
    # The Zenoh timestamp is wall time: far after the message times, relative to the first reading.
    assert len(readings) == 3 and readings[2].u.tolist() == [3.0] and readings[2].t > 1e6
    assert live.skipped_counts() == {"no_input": 1, "malformed": 1}


@pytest.mark.network
def test_a_live_sensor_survives_bad_readings_and_sends_what_the_law_decides(
    academic_path: str, tmp_path: Path, procs
) -> None:
    """``etpo sensor --source zenoh``: a device publishes readings (some broken) on the default raw
    key; the sensor counts the broken ones, never stops for one, and sends exactly the events the
    law decides on the good ones, ending at its horizon."""
    import argparse
    import json
    import time

    from service_procs import free_port

    from etpo.shared.zenoh_session import config_from_args, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting"]
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    summary = tmp_path / "sensor.json"
    sensor = procs(
        "sensor", "sensor", academic_path, *client, "--plant-id", "live1", "--source", "zenoh", "--horizon", "5",
        "--summary", str(summary), "--linger", "0",
    )  # fmt: skip
    sensor.wait_for_line("reading etpo/live1/raw/y", 30)
    good = [(0.5 * k, 1.0 + 0.3 * math.sin(0.7 * k)) for k in range(12)]  # t = 0 .. 5.5: the last is past 5
    bad = [b"oops", b'{"t": 1.25, "y": [1.0, 2.0]}', b'{"t": 0.75, "y": [1.0]}', b'{"t": 2.2, "y": [NaN]}']
    flags = argparse.Namespace(mode="client", connect=[endpoint], listen=[], cfg=None, no_multicast_scouting=True)
    with open_session(config_from_args(flags), "device") as device:
        pub = device.declare_publisher("etpo/live1/raw/y")
        for k, (t, y) in enumerate(good):
            pub.put(json.dumps({"t": t, "y": [y]}))
            if k == 3:
                for payload in bad:
                    pub.put(payload)
            time.sleep(0.01)
        assert sensor.wait(60) == 0, sensor.output
    s = json.loads(summary.read_text())
    reference = ReadingTrigger(example_design("academic").law, 1, 0)
    expected = list(reference.events([_r(t, y) for t, y in good if t <= 5.0]))
    assert s["ended"] == "ended" and s["samples_sent"] == len(expected) >= 3
    assert s["readings"]["skipped"] == {"malformed": 1, "outputs": 1, "backwards": 1, "nonfinite": 1}
    assert "bad reading (outputs)" in sensor.output


@pytest.mark.parametrize("flag", [["--policy", "periodic"], ["--monitor", "sampled"], ["--x0", "1,1"]])
def test_a_measured_source_refuses_the_simulator_s_flags(
    academic_path: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: list[str]
) -> None:
    rec = tmp_path / "ok.csv"
    rec.write_text("t_s,y_V\n0,2\n4,2.1\n")
    unreachable = ["-m", "client", "-e", "tcp/127.0.0.1:1", "--no-multicast-scouting"]
    code = etpo_main(["sensor", academic_path, *unreachable, "--source", "replay", str(rec), *flag])
    err = capsys.readouterr().err
    assert code == 2 and f"{flag[0]} is for the simulator" in err and err.count("\n") == 1


# -- one law on readings: the simulator's sampled monitor is the readings trigger -----------------------


@pytest.mark.parametrize(
    ("policy", "law", "noise"),
    [
        ("event", {}, 0.0),
        ("event", {"min_inter_event": 0.35}, 0.0),
        ("deadband", {}, 0.0),
        ("event", {}, 0.02),
    ],
    ids=["event", "min-inter-event", "deadband", "noisy"],
)
def test_the_sampled_monitor_is_the_readings_trigger_on_the_simulated_readings(policy, law, noise) -> None:
    """``SampleSource(monitor="sampled")`` sends exactly what :class:`ReadingTrigger` sends when fed the
    plant's readings every ``h`` seconds one by one (the same law, the same reasons, LATE included):
    the simulator has no event law of its own."""
    from dataclasses import replace

    from sim_helpers import example1

    d = example1(0.3)
    d = replace(d, law=replace(d.law, **law))
    h = 0.05
    src = SampleSource(d, monitor="sampled", h=h, policy=policy, deadband=0.1, noise_std=noise, seed=4)
    sampled = [(e.seq, e.t, e.reason, e.y.tolist()) for e in src]
    trigger = ReadingTrigger(d.law, d.system.r, d.system.m, deadband=0.1 if policy == "deadband" else None)
    if noise == 0.0:
        readings = simulated_readings(src.trajectory(h))
        one_by_one = [(e.seq, e.t, e.reason, e.y.tolist()) for e in trigger.events(readings)]
        np.testing.assert_allclose([s[1] for s in sampled], [o[1] for o in one_by_one], rtol=0, atol=1e-12)
        assert [(s[0], s[2]) for s in sampled] == [(o[0], o[2]) for o in one_by_one]
        np.testing.assert_allclose([s[3] for s in sampled], [o[3] for o in one_by_one], rtol=1e-12, atol=1e-12)
    assert len(sampled) > 3
    if law:
        assert "late" in {REASON_NAMES[s[2]] for s in sampled}
    if policy == "deadband":
        assert {REASON_NAMES[s[2]] for s in sampled} <= {"initial", "deadband"}


def test_a_batch_of_readings_is_offered_like_one_reading_at_a_time() -> None:
    """``offer_batch`` over random readings (inside and outside the band, with a minimum inter-event
    time pending) returns the events ``offer`` returns one reading at a time, with the same counts."""
    from etpo.shared.design_file import EventLawConfig

    rng = np.random.default_rng(7)
    for tau in (0.0, 0.3):
        law = EventLawConfig(0.2, 1.2, min_inter_event=tau)
        t = np.cumsum(rng.uniform(0.05, 0.15, 400))
        Y = np.abs(2.0 + np.cumsum(rng.normal(0, 0.08, (400, 2)), axis=0))
        one, batch = ReadingTrigger(law, 2, 0), ReadingTrigger(law, 2, 0)
        singles = [(i, ev) for i, ev in ((i, one.offer(Reading(t[i], Y[i]))) for i in range(400)) if ev is not None]
        got, i0 = [], 0
        while i0 < 400:
            found = batch.offer_batch(t[i0:], Y[i0:])
            if found is None:
                break
            got.append((i0 + found[0], found[1]))
            i0 += found[0] + 1
        assert [(i, e.seq, e.t, e.reason) for i, e in singles] == [(i, e.seq, e.t, e.reason) for i, e in got]
        assert one.stats.to_dict() == batch.stats.to_dict() and len(singles) > 10
