"""The fault matrix of issue 8: real processes, real Zenoh, loopback only.

Each test injects one fault into a running sensor -> router -> observer chain and checks what
the observer reports, how fast, how it recovers and where its estimate ends compared with the
offline (undisturbed) one. The numbers each test prints are the ones in docs/reliability.md.

Every design here is Example 1 with alpha = 0.1 (71 samples in its 10 s scenario, about 7 per
plant second after t = 2 s), so that a fault of a second always hits samples in flight.
"""

from __future__ import annotations

import itertools
import random
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fault_lab import GUARANTEED, Lab, Offline, offline, prewarmed, release, status_changes
from service_procs import free_port
from sim_helpers import example1

from etpo.observer_service.exits import EXIT_INCOMPLETE
from etpo.shared.design_file import Design
from etpo.shared.keys import PlantKeys
from etpo.shared.wire import EstimateStatus, SensorState, SensorStatus, encode_sample, encode_sensor_status

pytestmark = [pytest.mark.network]

TOL = 1e-9
TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def design() -> Design:
    return example1(0.1)


@pytest.fixture(scope="module")
def ref(design: Design) -> Offline:
    return offline(design)


def _design_path(lab: Lab) -> Path:
    return lab.tmp / "design.toml"


def _assert_final(plant: dict, ref: Offline) -> None:
    est = ref.final.estimate()
    np.testing.assert_allclose(plant["final"]["upper"], est.upper, rtol=0, atol=TOL)
    np.testing.assert_allclose(plant["final"]["lower"], est.lower, rtol=0, atol=TOL)


def _final_diff(plant: dict, ref: Offline) -> float:
    est = ref.final.estimate()
    up, lo = np.array(plant["final"]["upper"]), np.array(plant["final"]["lower"])
    return float(max(np.max(np.abs(up - est.upper)), np.max(np.abs(lo - est.lower))))


def _unproven(m, ref: Offline, speed: float, lag_s: float) -> bool:
    """The estimate ignores a sample older than ``lag_s`` wall seconds (more than may be in flight)."""
    older = [ev.seq for ev in ref.events if ev.t <= m.t - lag_s * speed]
    return bool(older) and older[-1] > m.seq


def _assert_guarantees_sound(
    ests, ref: Offline, speed: float, session: int, lag_s: float = 0.3, *, latest_only: bool = False
) -> tuple[int, list[float]]:
    """Every estimate published as guaranteed accounts for every sample older than ``lag_s``
    wall seconds (what may still be in flight), and equals the offline observer's at its time.

    With ``latest_only`` this holds for the last estimate published for each time (the one
    that stands); the wall times of the earlier ones that did not hold are returned.
    Returns ``(checked, superseded)``.
    """
    mine = [(w, m) for w, m in ests if m.session == session]
    latest = {m.t: (w, m) for w, m in mine}
    checked, superseded = 0, []
    for w, m in mine:
        if m.status not in GUARANTEED:
            continue
        if _unproven(m, ref, speed, lag_s):
            assert latest_only and latest[m.t][1] is not m, (
                f"guaranteed at t = {m.t} without every sample up to t - {lag_s * speed:g} (applied {m.seq})"
            )
            superseded.append(w)
            continue
        up, lo = ref.estimate_after(m.seq, m.t)
        np.testing.assert_allclose(m.upper, up, rtol=0, atol=TOL)
        np.testing.assert_allclose(m.lower, lo, rtol=0, atol=TOL)
        checked += 1
    return checked, superseded


# -- sensor killed -------------------------------------------------------------------------------


def test_sensor_sigkill_then_restart_is_stale_within_2s_and_resyncs_without_mixing(lab: Lab, design, ref) -> None:
    d = _design_path(lab)
    obs = lab.observer("observer", d, "--plant-id", "k1")
    first = lab.sensor("sensor1", d, "--plant-id", "k1", "--speed", "2")
    lab.recorder.wait_for("k1", design, lambda m: m.seq >= 15 and m.status == EstimateStatus.GUARANTEED, 30)
    killed = time.time()
    first.kill()
    stale = lab.recorder.wait_for("k1", design, lambda m: m.status == EstimateStatus.STALE, 10)
    second = lab.sensor("sensor2", d, "--plant-id", "k1", "--speed", "4")
    assert second.wait(60) == 0, second.output
    time.sleep(0.5)
    assert obs.stop() == 0, obs.output
    plant = lab.summary("observer")["plants"]["k1"]
    s2 = lab.summary("sensor2")
    sessions = lab.recorder.sample_sessions("k1", design)
    s1_id = sessions[0][1]
    sent_by_first = len({seq for _, sid, seq in sessions if sid == s1_id})
    # Detection: the killed sensor's token went with its socket.
    assert stale - killed < 2.0
    # Switch: explicit, logged, the dead session was stale (not live) when it was replaced.
    (a, b) = plant["switches"]
    assert (a["why"], a["new"]) == ("first contact", s1_id)
    # START and the first sample travel on different keys: whichever comes first switches (seq 0
    # may, because the old session's sensor is gone).
    replaced = (b["old"], b["new"], b["old_status"], b["old_live"])
    assert replaced == (s1_id, s2["session"], "stale", False) and b["why"] in ("start", "seq 0")
    assert f"replaced by {s2['session']:08x} ({b['why']})" in obs.output
    # No mixing: counts add up, the second session ends exactly as offline, and every estimate
    # of the second session equals the offline observer that saw only that session's samples.
    assert plant["received"] == {"accepted": sent_by_first + s2["samples_sent"]}
    assert (plant["session"], plant["status"], plant["lost"], plant["applied"]) == (s2["session"], "ended", 0, 71)
    _assert_final(plant, ref)
    ests = lab.recorder.estimates_of("k1", design)
    switch_wall = next(w for w, m in ests if m.session == s2["session"])
    assert all(m.session == s2["session"] for w, m in ests if w > switch_wall)
    checked, _ = _assert_guarantees_sound(ests, ref, 4.0, s2["session"])
    resynced = next(w for w, m in ests if m.session == s2["session"] and m.status == EstimateStatus.GUARANTEED)
    first_sample = next(w for w, sid, _ in sessions if sid == s2["session"])
    print(
        f"\nsensor SIGKILL: stale after {stale - killed:.3f} s; new session {s2['session']:08x} guaranteed "
        f"{resynced - first_sample:.3f} s after its first sample; {checked} estimates of it checked; "
        f"final diff {_final_diff(plant, ref):.1e}"
    )


def test_a_frozen_sensor_is_stale_after_its_lease_and_recovers_when_it_thaws(lab: Lab, design, ref) -> None:
    d = _design_path(lab)
    obs = lab.observer("observer", d, "--plant-id", "k2")
    sensor = lab.sensor("sensor", d, "--plant-id", "k2", "--speed", "2", "--lease", "1", "--linger", "3")
    lab.recorder.wait_for("k2", design, lambda m: m.seq >= 12 and m.status == EstimateStatus.GUARANTEED, 30)
    frozen = time.time()
    sensor.proc.send_signal(signal.SIGSTOP)
    try:
        stale = lab.recorder.wait_for("k2", design, lambda m: m.status == EstimateStatus.STALE, 10)
        time.sleep(1.0)
    finally:
        sensor.proc.send_signal(signal.SIGCONT)
    thawed = time.time()
    back = lab.recorder.wait_for("k2", design, lambda m: m.status == EstimateStatus.GUARANTEED and m.seq > 20, 30)
    assert sensor.wait(60) == 0, sensor.output
    time.sleep(0.3)
    assert obs.stop() == 0, obs.output
    plant = lab.summary("observer")["plants"]["k2"]
    sent = lab.summary("sensor")
    assert 0.5 < stale - frozen < 2.0  # the 1 s lease, not Zenoh's default 10 s
    assert plant["sensor_vanished"] >= 1 and plant["sessions"] == 1
    assert plant["received"] == {"accepted": sent["samples_sent"]}
    assert (plant["status"], plant["lost"]) == ("ended", 0)
    _assert_final(plant, ref)
    # Until the lease runs out a frozen sensor looks like a quiet one: the real-time estimates of
    # that window were published as guaranteed, and were superseded once the samples came.
    ests = lab.recorder.estimates_of("k2", design)
    checked, superseded = _assert_guarantees_sound(ests, ref, 2.0, sent["session"], latest_only=True)
    assert all(frozen <= w <= stale for w in superseded), (frozen, stale, superseded)
    print(
        f"\nsensor SIGSTOP, lease 1 s: stale after {stale - frozen:.3f} s; after SIGCONT guaranteed again in "
        f"{back - thawed:.3f} s; {checked} guaranteed estimates checked, {len(superseded)} real-time ones of the "
        f"lease window superseded; "
        f"final diff {_final_diff(plant, ref):.1e}"
    )


# -- observer killed -----------------------------------------------------------------------------


def test_observer_sigkill_then_restart_ends_as_the_uninterrupted_one(lab: Lab, design, ref) -> None:
    """Two observers are killed mid-run and restarted (pre-imported, so a restart costs what a
    restart costs); the sensor's cache holds 25 samples. The one with a checkpoint continues
    from it and ends exactly as an observer that never stopped; the one without finds the
    early samples gone from the cache, and says so."""
    d = _design_path(lab)
    ck = lab.tmp / "checkpoint.json"
    ck_flags = ["--checkpoint", str(ck), "--checkpoint-every", "0.2"]
    plain = ["--plant-id", "k3", "--until-end"]
    steady = lab.observer("steady", d, *plain)
    victim_ck = lab.observer("victim-ck", d, *plain, *ck_flags)
    victim = lab.observer("victim", d, *plain)
    again_ck = prewarmed(["observer", str(d), *lab.client(), *plain, *ck_flags, "--summary",
                          str(lab.summary_path("again-ck"))], "again-ck")  # fmt: skip
    again = prewarmed(["observer", str(d), *lab.client(), *plain, "--summary", str(lab.summary_path("again"))], "again")
    lab.procs += [again_ck, again]
    sensor = lab.sensor("sensor", d, "--plant-id", "k3", "--speed", "1.5", "--cache", "25", "--linger", "2")
    lab.recorder.wait_for("k3", design, lambda m: m.seq >= 30, 30)
    victim_ck.kill()
    victim.kill()
    time.sleep(0.5)
    release(again_ck)
    release(again)
    for p in (sensor, steady, again_ck):
        assert p.wait(60) == 0, p.output
    assert again.wait(60) == EXIT_INCOMPLETE, again.output  # --until-end: the stream it followed is incomplete
    sent = lab.summary("sensor")
    n = sent["samples_sent"]
    ok, ck_run, lossy = (lab.summary(k)["plants"]["k3"] for k in ("steady", "again-ck", "again"))
    restarted = lab.summary("again-ck")
    assert restarted["restored_plants"] == ["k3"] and restarted["checkpoints_written"] > 0
    # With the checkpoint: what it held is replayed by the cache and skipped, the rest applied.
    assert ck_run["final"] == ok["final"]  # bit-identical to the uninterrupted observer
    _assert_final(ck_run, ref)
    assert ck_run["received"] == {"accepted": n} and ck_run["lost"] == 0 and ck_run["status"] == "ended"
    assert ck_run["replayed"] > 0
    # Without: the cache no longer has the first samples; the loss is counted to the sample.
    assert lossy["lost"] > 0 and lossy["lost"] == n - lossy["received"]["accepted"]
    assert lossy["status"] == "unguaranteed" and lossy["gap_log"][0]["recovered"] is False
    assert lossy["gap_log"][0]["first"] == 0
    print(
        f"\nobserver SIGKILL after 30 samples, restarted 0.5 s later: with checkpoint replayed "
        f"{ck_run['replayed']}, applied the rest, "
        f"final diff to the uninterrupted observer {_final_diff(ck_run, ref):.1e}; without: lost {lossy['lost']} "
        f"of {n} (cache 25), status {lossy['status']}, final diff {_final_diff(lossy, ref):.1e}"
    )


# -- router killed -------------------------------------------------------------------------------


def test_router_sigkill_and_restart_on_the_same_port_both_services_reconnect(lab: Lab, design, ref) -> None:
    """One router outage of ~1.5 s hits two sensors: one with the default cache (everything
    recovered, count sent = count applied) and one whose cache holds 2 samples (the loss is
    detected, counted exactly and reported)."""
    d = _design_path(lab)
    obs = lab.observer("observer", d, "--plants", "etpo/r-$*/y")
    big = lab.sensor("big", d, "--plant-id", "r-big", "--speed", "1.5", "--linger", "3")
    small = lab.sensor("small", d, "--plant-id", "r-small", "--speed", "1.5", "--cache", "2", "--linger", "3")
    lab.recorder.wait_for("r-big", design, lambda m: m.seq >= 10 and m.status == EstimateStatus.GUARANTEED, 30)
    pids = {p.name: p.proc.pid for p in (obs, big, small)}
    killed = time.time()
    lab.router.kill()
    time.sleep(1.5)
    up = time.time()
    lab.router = lab.start_router()
    back = lab.recorder.wait_for("r-big", design, lambda m: m.status == EstimateStatus.GUARANTEED and m.seq > 20, 30)
    assert big.wait(60) == 0 and small.wait(60) == 0
    time.sleep(0.5)
    assert obs.stop() == 0, obs.output
    assert {p.name: p.proc.pid for p in (obs, big, small)} == pids  # nobody was restarted
    plants = lab.summary("observer")["plants"]
    ok, lossy = plants["r-big"], plants["r-small"]
    for name, plant in (("big", ok), ("small", lossy)):
        assert plant["sensor_vanished"] >= 1, (name, plant)
        assert plant["sessions"] == 1
    assert ok["received"] == {"accepted": lab.summary("big")["samples_sent"]}
    assert (ok["status"], ok["lost"]) == ("ended", 0)
    _assert_final(ok, ref)
    n_small = lab.summary("small")["samples_sent"]
    assert lossy["lost"] > 0 and lossy["lost"] == n_small - lossy["received"]["accepted"]
    assert lossy["status"] == "unguaranteed" and not lossy["guaranteed"]
    assert any(g["recovered"] is False for g in lossy["gap_log"])
    # The observer saw the sensors go when the router died and come back when it restarted (its
    # stale estimates of the outage reached nobody: there was no router to carry them).
    (gone, returned), *_ = ok["outages"]
    assert killed <= gone < killed + 1.0 and up <= returned < up + 5.0
    _, superseded = _assert_guarantees_sound(
        lab.recorder.estimates_of("r-big", design), ref, 1.5, lab.summary("big")["session"], latest_only=True
    )
    print(
        f"\nrouter SIGKILL 1.5 s: sensors marked gone {gone - killed:.3f} s after, back {returned - up:.3f} s after "
        f"the restart, estimates guaranteed again {back - up:.3f} s after it ({len(superseded)} superseded); "
        f"default cache lost 0 of {ok['received']['accepted']}; cache 2 lost {lossy['lost']} of {n_small}, "
        f"final diff {_final_diff(lossy, ref):.1e}, status {lossy['status']}"
    )


# -- lossy link -----------------------------------------------------------------------------------


def test_a_flaky_link_loses_nothing_the_cache_holds_and_flags_every_unproven_estimate(lab: Lab, design, ref) -> None:
    """The sensors reach the router through a proxy whose link fails every 1.2-2 s for 0.4 s
    (connections reset: what was in flight is lost). With the default cache every sample is
    recovered; with a cache of 2 the losses are detected and counted exactly. While the link is
    down or samples are missing, no estimate is published as guaranteed."""
    d = _design_path(lab)
    proxy_port = free_port()
    via = f"tcp/127.0.0.1:{proxy_port}"
    obs = lab.observer("observer", d, "--plants", "etpo/l-$*/y")
    # Imports done before the proxy starts: a sensor must open its session before the first cut
    # (1.2 s after the proxy is up), and an import under load can take longer than that.
    big = lab.sensor("big", d, "--plant-id", "l-big", "--speed", "1", "--linger", "3", endpoint=via, warm=True)
    small = lab.sensor(
        "small", d, "--plant-id", "l-small", "--speed", "1", "--cache", "2", "--linger", "3", endpoint=via, warm=True
    )
    proxy = lab.spawn(
        [sys.executable, str(TESTS / "flaky_proxy.py"), "--listen", f"127.0.0.1:{proxy_port}",
         "--target", f"127.0.0.1:{lab.port}", "--every", "1.2:2.0", "--down", "0.4", "--seed", "3"],
        "flaky proxy",
    )  # fmt: skip
    proxy.wait_for_line("listening on", 15)
    release(big)
    release(small)
    assert big.wait(90) == 0, big.output
    assert small.wait(90) == 0, small.output
    time.sleep(0.5)
    t_stop = time.monotonic()
    # A stuck shutdown would end with EXIT_STUCK and the guard's line (plus py-spy stacks) in the output.
    assert obs.stop() == 0, obs.output
    stop_s = time.monotonic() - t_stop
    cuts = [float(line.split()[-1]) for line in proxy.lines if " cut at " in line]
    ups = [float(line.split()[-1]) for line in proxy.lines if " up at " in line]
    plants = lab.summary("observer")["plants"]
    ok, lossy = plants["l-big"], plants["l-small"]
    assert len(cuts) >= 4 and ok["sensor_vanished"] >= 3, (cuts, ok)
    assert ok["received"] == {"accepted": lab.summary("big")["samples_sent"]}
    assert (ok["status"], ok["lost"]) == ("ended", 0)
    _assert_final(ok, ref)
    ok_ests = lab.recorder.estimates_of("l-big", design)
    checked, _ = _assert_guarantees_sound(ok_ests, ref, 1.0, lab.summary("big")["session"])
    n_small = lab.summary("small")["samples_sent"]
    assert lossy["lost"] > 0 and lossy["lost"] == n_small - lossy["received"]["accepted"]
    # After the first permanent loss nothing is guaranteed again in that session.
    lossy_ests = lab.recorder.estimates_of("l-small", design)
    first_loss = min(g["closed"] for g in lossy["gap_log"] if g["recovered"] is False)
    assert not [m for w, m in lossy_ests if w > first_loss + 0.05 and m.status in GUARANTEED]
    # Not flagged longer than needed: after each repair the big-cache plant is trusted again soon.
    changes = status_changes(ok_ests)
    delays = []
    for u in ups:
        later = [w for w, _, s in changes if w > u and s == "guaranteed"]
        if later and later[0] < u + 5:
            delays.append(later[0] - u)
    assert delays and max(delays) < 2.0, (delays, changes)
    unproven = sum(b[0] - a[0] for a, b in itertools.pairwise(changes) if a[2] not in ("guaranteed", "ended"))
    print(
        f"\nflaky link: {len(cuts)} cuts of 0.4 s; default cache lost 0 of {ok['received']['accepted']} "
        f"(vanished {ok['sensor_vanished']}x, {unproven:.2f} s flagged, back to guaranteed {min(delays):.2f}-"
        f"{max(delays):.2f} s after each repair, {checked} guaranteed estimates checked); cache 2 lost "
        f"{lossy['lost']} of {n_small}, zenoh reported {lossy['zenoh_missed']}, "
        f"final diff {_final_diff(lossy, ref):.1e}; observer stopped {stop_s:.2f} s after SIGTERM"
    )


# -- duplicates and reordering --------------------------------------------------------------------


def test_duplicated_and_reordered_samples_over_zenoh_are_applied_once_in_order(lab: Lab, design, ref) -> None:
    """A hand-made sensor publishes its 71 samples shuffled (within windows of 8) with 20 of
    them sent twice; the observer applies each once, in order, and ends exactly as offline."""
    d = _design_path(lab)
    obs = lab.observer("observer", d, "--plant-id", "dup", "--until-end")
    sid = 0x8ABCDEF1
    keys = PlantKeys.for_plant("dup")
    session = lab.session
    token = session.liveliness().declare_token(keys.alive_session(sid))
    opts = {"congestion_control": zenoh.CongestionControl.BLOCK, "reliability": zenoh.Reliability.RELIABLE}
    status = session.declare_publisher(keys.status, **opts)
    samples = session.declare_publisher(keys.samples, **opts)
    try:
        T = design.scenario.horizon

        def st_(state: SensorState, last: int, t: float) -> bytes:
            return encode_sensor_status(design.design_id, SensorStatus(sid, state, last, t, T, 0.0, 0.0, True))

        status.put(st_(SensorState.START, -1, 0.0))
        rng = random.Random(11)
        order = list(range(len(ref.events)))
        for i in range(0, len(order), 8):
            window = order[i : i + 8]
            rng.shuffle(window)
            order[i : i + 8] = window
        dups = rng.sample(range(len(ref.events)), 20)
        for i in dups:
            order.insert(min(len(order), order.index(i) + rng.randint(1, 10)), i)
        for i in order:
            samples.put(encode_sample(design.design_id, sid, ref.events[i]))
        status.put(st_(SensorState.END, ref.events[-1].seq, T))
        time.sleep(0.3)
        token.undeclare()  # the sensor leaves after END (an unauthenticated END ends --until-end then)
        assert obs.wait(30) == 0, obs.output
    finally:
        for e in (samples, status):
            e.undeclare()
    plant = lab.summary("observer")["plants"]["dup"]
    assert plant["received"] == {"accepted": len(ref.events), "duplicate": 20}
    assert (plant["status"], plant["lost"], plant["applied"]) == ("ended", 0, len(ref.events))
    _assert_final(plant, ref)
    assert plant["gaps"] > 0  # the shuffling was seen and repaired
    applied = [m.seq for _, m in lab.recorder.estimates_of("dup", design)]
    assert applied == sorted(applied)  # estimates follow the samples in order
    print(f"\nduplicates/reordering: {len(order)} deliveries -> {plant['received']}, {plant['gaps']} gaps repaired")
