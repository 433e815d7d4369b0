"""Many plants: one sensor process hosting several, observers sharing them by key expression (issue 8).

The small soak run (``etpo bench soak --quick``) is in test_soak.py."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from fault_lab import Lab, offline
from service_procs import free_port

from etpo.cli import main as etpo_main
from etpo.demo import example_design
from etpo.sensor_service.fleet import fleet_ids, fleet_specs, fleet_x0
from etpo.shared.design_file import save_design

SPREAD = 0.5


@pytest.fixture(scope="module")
def design():
    return example_design("academic")


def test_fleet_plants_share_one_simulator_and_still_match_plants_run_alone(design) -> None:
    specs = fleet_specs(design, "f", 4, SPREAD)
    assert [s.plant_id for s in specs] == fleet_ids("f", 4) == ["f-0", "f-1", "f-2", "f-3"]
    assert len({id(s.source.plant) for s in specs}) == 1
    for k, spec in enumerate(specs):
        alone = offline(design, x0=fleet_x0(design.scenario.x0, k, 4, SPREAD))
        mine = list(spec.source)
        assert [(e.seq, e.t) for e in mine] == [(e.seq, e.t) for e in alone.events]
        assert all(np.array_equal(a.y, b.y) for a, b in zip(mine, alone.events, strict=True))
    np.testing.assert_array_equal(fleet_x0(design.scenario.x0, 3, 4, SPREAD), 0.5 * design.scenario.x0)


@pytest.mark.network
def test_two_sensor_processes_of_three_plants_and_observers_split_by_key_expression(tmp_path: Path, design) -> None:
    path = tmp_path / "design.toml"
    save_design(design, path)
    lab = Lab(tmp_path, retry=False)
    try:
        line1 = lab.observer("line1", path, "--plants", "etpo/line1-$*/y", "--until-end")
        line2 = lab.observer("line2", path, "--plants", "etpo/line2-$*/y", "--until-end")
        # Not --until-end: it would stop as soon as the plants it has seen so far are over, which
        # may be before the second sensor's first sample arrives.
        every = lab.observer("every", path, "--plants", "etpo/*/y")
        sensors = [
            lab.sensor(
                f"s-{base}", path, "--plant-id", base, "--plants", "3", "--x0-spread", str(SPREAD), "--speed", "0"
            )
            for base in ("line1", "line2")
        ]
        for p in (*sensors, line1, line2):
            assert p.wait(60) == 0, p.output
        for k in range(3):  # the plants come in any order; each is logged once
            for base in ("line1", "line2"):
                every.wait_for_line(f"now following plant {base}-{k}", 30)
        time.sleep(1.0)  # the sensors have exited: their END messages are at most in flight
        assert every.stop() == 0, every.output
    finally:
        lab.close()
    shards = {name: lab.summary(name)["plants"] for name in ("line1", "line2")}
    assert sorted(shards["line1"]) == fleet_ids("line1", 3)
    assert sorted(shards["line2"]) == fleet_ids("line2", 3)
    both = lab.summary("every")["plants"]
    assert sorted(both) == sorted([*shards["line1"], *shards["line2"]])
    for base in ("line1", "line2"):
        sent = lab.summary(f"s-{base}")
        assert sent["plant_count"] == 3 and sent["ended"] == ["ended"]
        for k, pid in enumerate(fleet_ids(base, 3)):
            ref = offline(design, x0=fleet_x0(design.scenario.x0, k, 3, SPREAD))
            est = ref.final.estimate()
            for plant in (shards[base][pid], both[pid]):
                assert (
                    plant["received"]
                    == {"accepted": sent["plants"][pid]["samples_sent"]}
                    == {"accepted": len(ref.events)}
                )
                assert (plant["status"], plant["lost"]) == ("ended", 0)
                np.testing.assert_allclose(plant["final"]["upper"], est.upper, rtol=0, atol=1e-9)
                np.testing.assert_allclose(plant["final"]["lower"], est.lower, rtol=0, atol=1e-9)
            assert shards[base][pid]["final"] == both[pid]["final"]
    finals = {pid: tuple(p["final"]["upper"]) for pid, p in both.items()}
    assert len(set(finals.values())) == 3  # the spread makes the plants of a line differ (lines are alike)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sensor", "{design}", "--plants", "0"], "--plants must be at least 1"),
        (["sensor", "{design}", "--plants", "3", "--x0-spread", "1.5"], "--x0-spread must be between 0 and 1"),
        (["sensor", "{design}", "--x0-spread", "0.5"], "--x0-spread needs --plants"),
        (["sensor", "{design}", "--plant-id", "x" * 63, "--plants", "20"], "invalid plant id"),
        (["sensor", "{design}", "--plants", "2", "--rerun", "spawn"], "--rerun shows one plant"),
        (["observer", "{design}", "--max-plants", "0"], "--max-plants must be at least 1"),
        (["observer", "{design}", "--checkpoint", "/no/such/dir/ck.json"], "does not exist"),
        (["observer", "{design}", "--checkpoint-every", "-1"], "--checkpoint-every must be"),
        (["sensor", "{design}", "--lease", "0.01"], "--lease must be between"),
        (["observer", "{design}", "--lease", "nan"], "--lease must be between"),
    ],
)
def test_bad_fleet_and_reliability_flags_are_one_line_and_exit_2(argv, message, tmp_path: Path, design, capsys) -> None:
    path = tmp_path / "design.toml"
    save_design(design, path)
    args = [a.format(design=path, port=free_port()) for a in argv]
    rc = etpo_main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0], err
