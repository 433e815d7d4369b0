"""A plant-id flood against a real observer process on loopback (issue 17, part 6).

10,000 invented plant ids, each with one forged sample that decodes (the design id is on the wire,
no secret), are published through the router in a bounded loop. The observer's CPU time and resident
memory are read from ``/proc/PID/{stat,status}`` before and after; the numbers printed are the ones in
docs/benchmarks.md ("Plant-id flood"). A real plant started after the flood is followed and ends;
SIGTERM then exits 0 with the summary written.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
import zenoh
from fault_lab import Lab
from sim_helpers import example1

from etpo.shared.design_file import Design
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateStatus, SensorState, SensorStatus, encode_sample, encode_sensor_status

pytestmark = [pytest.mark.network]

FLOOD = 10_000
#: ``--plant-idle`` of these runs: the flood's plants are forgotten this long after it.
IDLE = 3.0


@pytest.fixture(scope="module")
def design() -> Design:
    return example1(0.3)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MB (``VmRSS`` of ``/proc/PID/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def _settle(pid: int, idle_cpu: float = 0.05, timeout: float = 60.0) -> float:
    """Wait until the process uses less than ``idle_cpu`` s of CPU per 0.5 s; returns its CPU time."""
    deadline = time.monotonic() + timeout
    last = cpu_seconds(pid)
    while time.monotonic() < deadline:
        time.sleep(0.5)
        now = cpu_seconds(pid)
        if now - last < idle_cpu:
            return now
        last = now
    raise AssertionError(f"process {pid} still busy after {timeout} s")


def _flood(session: zenoh.Session, design: Design, per_id: int, count: int = FLOOD, prefix: str = "flood") -> float:
    """Put the first ``per_id`` samples of a forged session on each of ``count`` invented plant ids;
    returns the wall seconds it took."""
    payloads = [encode_sample(design.design_id, 0x1234, ev) for ev in list(SampleSource(design))[:per_id]]
    t0 = time.monotonic()
    for i in range(count):  # bounded
        for payload in payloads:
            session.put(f"etpo/{prefix}-{i}/y", payload)
    return time.monotonic() - t0


def _flood_then_a_real_plant(lab: Lab, design: Design, per_id: int, *flags: str) -> dict:
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plants", "etpo/*/y", "--plant-idle", str(IDLE), *flags)
    pid = obs.proc.pid
    cpu0 = _settle(pid)
    rss0 = rss_mb(pid)
    took = _flood(lab.session, design, per_id)
    cpu_flood = _settle(pid) - cpu0
    rss_peak = rss_mb(pid)
    started = time.monotonic()
    # --linger: its token stays while the flood's plants are forgotten, so the real one is kept.
    sensor = lab.sensor("sensor", d, "--plant-id", "real", "--speed", "4", "--linger", "30")
    lab.recorder.wait_for("real", design, lambda m: m.status == EstimateStatus.ENDED, 30)
    followed_in = time.monotonic() - started
    time.sleep(IDLE + 2.0)  # the flood's plants are forgotten
    cpu1 = _settle(pid)
    rss1 = rss_mb(pid)
    assert obs.stop() == 0, obs.output  # SIGTERM after the flood: 0, summary written
    assert sensor.stop() == 0, sensor.output
    summary = lab.summary("observer")
    real = summary["plants"]["real"]
    sent = lab.summary("sensor")["samples_sent"]
    assert (real["status"], real["lost"], real["received"]["accepted"]) == ("ended", 0, sent)
    print(
        f"\nflood of {FLOOD} ids x {per_id} sample(s) {' '.join(flags) or '(default --max-plants)'}: put in "
        f"{took:.2f} s; observer CPU {cpu_flood:.2f} s for the flood, {cpu1 - cpu0:.2f} s in all; RSS {rss0:.1f} MB "
        f"before, {rss_peak:.1f} MB after the flood, {rss1:.1f} MB once forgotten ({100 * (rss1 / rss0 - 1):+.1f} %); "
        f"real plant ended {followed_in:.2f} s after its sensor started; made {summary['forgotten']} flood plants "
        f"(forgotten), evicted {summary['evicted']}, unrouted {summary['unrouted']}, dropped "
        f"from probation {summary['probation_dropped']}"
    )
    return {
        "cpu_flood_s": cpu_flood,
        "rss_before_mb": rss0,
        "rss_after_mb": rss1,
        "real_ended_after_s": followed_in,
        "summary": summary,
    }


@pytest.mark.parametrize("per_id", [1, 2])
def test_a_flood_against_the_default_table_then_a_real_plant_is_followed_and_ended(
    lab: Lab, design: Design, per_id: int
) -> None:
    """The default ``--max-plants`` (100). One sample per id: held on probation, no plant made. Two:
    100 plants fill the table, the rest are refused, and the real plant takes a quiet one's slot."""
    n = _flood_then_a_real_plant(lab, design, per_id)
    s = n["summary"]
    if per_id == 2:
        # Most of the flood refused, by the message (the exact count is tests/test_plant_flood.py's).
        assert s["evicted"] >= 1 and s["unrouted"]["capacity"] >= FLOOD
    else:
        assert s["evicted"] == 0 and s["forgotten"] == 0 and s["probation_dropped"] == FLOOD
    assert n["real_ended_after_s"] < 15.0  # its 10 s horizon at speed 4, then the END: within seconds
    assert set(s["plants"]) == {"real"}  # the flood's plants were forgotten
    assert n["cpu_flood_s"] < 5.0
    assert n["rss_after_mb"] <= 1.10 * n["rss_before_mb"]


def test_forged_plants_that_pass_probation_fill_a_table_of_10000_once(lab: Lab, design: Design) -> None:
    """Two forged samples per id make 10,000 plants at ``--max-plants 10000`` (a table sized beyond the
    fleet): a few seconds of CPU, and each is forgotten ``--plant-idle`` later. Their memory goes back
    to Python's allocator, not to the OS (about 6 kB of plant state each, fragmented): a second flood
    reuses it. This is why the default table is a fleet's size."""
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plants", "etpo/*/y", "--plant-idle", str(IDLE), "--max-plants", "10000")
    pid = obs.proc.pid
    cpu0, rss0 = _settle(pid), rss_mb(pid)
    rounds = []
    for r in range(2):
        _flood(lab.session, design, 2, prefix=f"flood{r}")
        cpu = _settle(pid)
        time.sleep(IDLE + 2.0)
        rounds.append((cpu - (rounds[-1][2] if rounds else cpu0), rss_mb(pid), _settle(pid)))
    assert obs.stop() == 0, obs.output
    s = lab.summary("observer")
    assert s["forgotten"] + len(s["plants"]) == 2 * FLOOD and s["forgotten"] >= FLOOD
    (cpu1, rss1, _), (cpu2, rss2, _) = rounds
    print(
        f"\nflood of {FLOOD} ids x 2 samples (--max-plants 10000), twice: observer CPU {cpu1:.2f} s and "
        f"{cpu2:.2f} s; RSS {rss0:.1f} MB before, {rss1:.1f} MB after the first (forgotten), {rss2:.1f} MB after "
        f"the second ({100 * (rss2 / rss1 - 1):+.1f} %)"
    )
    assert cpu1 < 10.0 and cpu2 < 10.0
    assert rss2 <= 1.10 * rss1  # the second flood reuses the first's memory


def test_forged_real_time_starts_stop_costing_cpu_once_quiet(lab: Lab, design: Design) -> None:
    """1,000 invented plants, each with a forged START (speed 1, horizon 1e9) and a sample: their
    real-time grid runs while they are fresh (they look like real plants), then stops once they
    have been quiet for --gap-timeout + 5 s without a live sensor. Before: half a core, forever."""
    d = lab.tmp / "design.toml"
    obs = lab.observer("observer", d, "--plants", "etpo/*/y", "--gap-timeout", "1", "--max-plants", "2000")
    pid = obs.proc.pid
    _settle(pid)
    now = time.time()
    start = encode_sensor_status(
        design.design_id, SensorStatus(0x1234, SensorState.START, -1, 0.0, 1e9, 1.0, now, True)
    )
    sample = encode_sample(design.design_id, 0x1234, next(iter(SampleSource(design))))
    for i in range(1000):  # bounded
        lab.session.put(f"etpo/fake-{i}/sensor/status", start)
        lab.session.put(f"etpo/fake-{i}/y", sample)
    time.sleep(1.0 + 5.0 + 2.0)  # gap timeout + 5 s: dormant
    c0 = cpu_seconds(pid)
    time.sleep(5.0)
    busy = (cpu_seconds(pid) - c0) / 5.0
    assert obs.stop() == 0, obs.output
    s = lab.summary("observer")
    assert len(s["plants"]) == 1000 and s["dormant_skips"] >= 1000
    print(f"\n1,000 forged real-time STARTs: observer busy {100 * busy:.1f} % of a core once they are quiet")
    assert busy < 0.05
