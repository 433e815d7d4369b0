"""Three hosts in network namespaces: router, sensor and observer, joined by veth links.

Each process runs in its own namespace (``ip netns exec``) and knows only the router's address
on its link; the sensor and observer hosts cannot reach each other, so everything they exchange
crosses the router host. Bytes and packets are read from the sensor link's interface counters.
Faults act on the sensor link: random drop (nftables), added delay (a userspace proxy on the
router host), and the link cut and restored.

The raw tests check the lab itself with a bare Zenoh publisher and subscriber (the same
AdvancedPublisher cache and AdvancedSubscriber recovery as the services); the service tests run
``etpo router``, ``etpo sensor`` and ``etpo observer``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from netlab import Counters, NetLab, netns_unavailable_reason, remove_stale
from service_procs import ServiceProcess, etpo_command
from sim_helpers import example1

from etpo.design_tool.replay import replay
from etpo.resources import example_plant
from etpo.shared.design_file import load_design, save_design
from etpo.shared.plant_file import load_plant_file
from etpo.shared.readings import record_readings
from etpo.shared.record import RecordColumns, load_record
from etpo.shared.secure import secure_configs

_REASON = netns_unavailable_reason()
pytestmark = [
    pytest.mark.network,
    pytest.mark.slow,
    pytest.mark.skipif(_REASON is not None, reason=f"multi-host test skipped: {_REASON}"),
]

TESTS = Path(__file__).resolve().parent
PROBE = str(TESTS / "zenoh_probe.py")
PROXY = str(TESTS / "delay_proxy.py")
ROUTER_PORT = 7447
PROXY_PORT = 7448
SECURE_PORT = 7449


@pytest.fixture
def lab() -> Iterator[NetLab]:
    remove_stale()
    with NetLab() as net:
        yield net


@pytest.fixture
def spawn(lab: NetLab) -> Iterator[Callable[..., ServiceProcess]]:
    """``spawn(host, cmd, name)`` runs ``cmd`` on ``host``; every process is stopped at teardown."""
    started: list[ServiceProcess] = []

    def start(host: str, cmd: list[str], name: str) -> ServiceProcess:
        proc = ServiceProcess([*lab.exec_prefix(host), *cmd], name)
        started.append(proc)
        return proc

    try:
        yield start
    finally:
        # Processes before namespaces (the lab fixture closes after this one).
        for proc in reversed(started):
            proc.stop(timeout=10)


def start_router(lab: NetLab, spawn: Callable[..., ServiceProcess]) -> ServiceProcess:
    router = spawn("router", etpo_command("router", "-l", f"tcp/0.0.0.0:{ROUTER_PORT}"), "router")
    router.wait_for_line("listening on", timeout=30)
    return router


def start_delay_proxy(lab: NetLab, spawn: Callable[..., ServiceProcess], delay_ms: float) -> str:
    """A delay proxy on the router host in front of the router; returns the sensor's endpoint."""
    proxy = spawn(
        "router",
        [
            sys.executable,
            PROXY,
            "--listen",
            f"{lab.ROUTER_FOR_SENSOR}:{PROXY_PORT}",
            "--target",
            f"127.0.0.1:{ROUTER_PORT}",
            "--delay-ms",
            str(delay_ms),
            "--max-seconds",
            "300",
        ],
        "delay proxy",
    )
    proxy.wait_for_line("listening on", timeout=15)
    return f"tcp/{lab.ROUTER_FOR_SENSOR}:{PROXY_PORT}"


# --- the lab with a raw publisher and subscriber ---------------------------------------------

RAW_COUNT = 150
RAW_INTERVAL = 0.01


def run_raw(
    lab: NetLab,
    spawn: Callable[..., ServiceProcess],
    *,
    sensor_endpoint: str | None = None,
    during: Callable[[ServiceProcess], None] | None = None,
    lease_ms: int | None = None,
) -> tuple[dict, float]:
    """Publish RAW_COUNT samples sensor -> router -> observer; returns the subscriber's report."""
    sub = spawn(
        "observer",
        [
            sys.executable,
            PROBE,
            "sub",
            "-e",
            f"tcp/{lab.ROUTER_FOR_OBSERVER}:{ROUTER_PORT}",
            "--key",
            "etpo/lab/y",
            "--count",
            str(RAW_COUNT),
            "--timeout",
            "60",
            "--token",
            "etpo/lab/sensor/alive",
        ],
        "subscriber",
    )
    sub.wait_for_line("^ready", timeout=30)
    start = time.monotonic()
    pub = spawn(
        "sensor",
        [
            sys.executable,
            PROBE,
            "pub",
            "-e",
            sensor_endpoint or f"tcp/{lab.ROUTER_FOR_SENSOR}:{ROUTER_PORT}",
            "--key",
            "etpo/lab/y",
            "--count",
            str(RAW_COUNT),
            "--interval",
            str(RAW_INTERVAL),
            "--linger",
            "20",
            "--token",
            "etpo/lab/sensor/alive",
            *(["--lease-ms", str(lease_ms)] if lease_ms else []),
        ],
        "publisher",
    )
    if during is not None:
        during(pub)
    report = json.loads(sub.wait_for_line(r"^\{", timeout=90).string)
    elapsed = time.monotonic() - start
    assert sub.wait(timeout=20) == 0, sub.output
    pub.stop()
    return report, elapsed


def test_hosts_reach_only_the_router(lab: NetLab) -> None:
    assert lab.ping("sensor", lab.ROUTER_FOR_SENSOR)
    assert lab.ping("observer", lab.ROUTER_FOR_OBSERVER)
    assert not lab.ping("sensor", lab.OBSERVER, timeout_s=0.3)
    assert not lab.ping("observer", lab.SENSOR, timeout_s=0.3)


def test_raw_samples_cross_the_router_host_and_show_on_the_sensor_link(
    lab: NetLab, spawn: Callable[..., ServiceProcess]
) -> None:
    start_router(lab, spawn)
    before = lab.counters("sensor")
    report, _ = run_raw(lab, spawn)
    used = lab.counters("sensor") - before
    assert report["received"] == list(range(RAW_COUNT))
    assert report["missed"] == 0
    # Every sample is at least 8 bytes of payload in its own TCP segment (10 ms apart, no batching).
    assert used.tx_bytes > RAW_COUNT * 8
    assert used.tx_packets >= RAW_COUNT
    print(f"\nraw: {RAW_COUNT} samples -> sensor link tx {used.tx_bytes} B / {used.tx_packets} packets")


@pytest.mark.skipif(shutil.which("nft") is None, reason="nft (nftables) is not installed")
def test_raw_random_drop_on_the_sensor_link_loses_nothing(lab: NetLab, spawn: Callable[..., ServiceProcess]) -> None:
    start_router(lab, spawn)
    lab.drop_random(5)
    report, elapsed = run_raw(lab, spawn)
    dropped = lab.dropped_packets()
    assert dropped > 0, "the drop rule never fired"
    assert report["received"] == list(range(RAW_COUNT))
    print(f"\nraw drop 1/5: {dropped} packets dropped, all {RAW_COUNT} samples in order in {elapsed:.2f} s")


def test_raw_delay_proxy_delays_and_loses_nothing(lab: NetLab, spawn: Callable[..., ServiceProcess]) -> None:
    start_router(lab, spawn)
    endpoint = start_delay_proxy(lab, spawn, delay_ms=200)
    report, elapsed = run_raw(lab, spawn, sensor_endpoint=endpoint)
    assert report["received"] == list(range(RAW_COUNT))
    # The session setup alone crosses the proxy several times.
    assert elapsed > RAW_COUNT * RAW_INTERVAL + 0.4
    print(f"\nraw delay 200 ms: all {RAW_COUNT} samples in order in {elapsed:.2f} s")


@pytest.mark.parametrize("lease_ms", [None, 1000])
def test_raw_link_cut_and_restored_loses_nothing(
    lab: NetLab, spawn: Callable[..., ServiceProcess], lease_ms: int | None
) -> None:
    """A 3 s cut: within the default 10 s lease TCP rides it out; past a 1 s lease the router
    drops the publisher's session (its liveliness token goes), the client reconnects, and the
    subscriber recovers what it missed from the publisher's cache."""
    start_router(lab, spawn)

    def cut(publisher: ServiceProcess) -> None:
        publisher.wait_for_line("^publishing", timeout=30)
        time.sleep(0.3)
        lab.set_link(False)
        time.sleep(3.0)
        lab.set_link(True)

    report, elapsed = run_raw(lab, spawn, during=cut, lease_ms=lease_ms)
    assert report["received"] == list(range(RAW_COUNT))
    assert elapsed > 3.0
    expected_token = ["alive"] if lease_ms is None else ["alive", "gone", "alive"]
    assert report["token"] == expected_token
    print(f"\nraw cut 3 s, lease {lease_ms or 10000} ms: token {report['token']}, all samples in {elapsed:.2f} s")


# --- the services ------------------------------------------------------------------------------

SPEED = 2.0  # plant seconds per wall second: the 10 s scenario takes 5 s, long enough to cut into
PERIOD = 0.1  # the periodic baseline's period [plant s]
#: How long the router waits for the sensor before it drops the session (default 10 s), for the
#: cut only: a cut of 3 s then outlasts it, so the observer sees the sensor vanish and come back.
#: (Under random drop a short lease would be outlasted by TCP's retransmission back-off.)
SENSOR_LEASE_JSON5 = "{transport: {link: {tx: {lease: 1000, keep_alive: 4}}}}"


@dataclass
class ServiceRun:
    """One sensor session measured on the sensor link, with what the observer reported."""

    plant_id: str
    sensor: dict
    observer: dict
    link: Counters
    changes: list
    last: list
    dropped: int

    @property
    def plant(self) -> dict:
        return self.observer["plants"][self.plant_id]


class ServiceLab:
    """The lab with a router running, to run sensor sessions through it one after the other."""

    def __init__(self, lab: NetLab, tmp: Path) -> None:
        self.lab = lab
        self.tmp = tmp
        self.design = tmp / "academic.design.toml"
        save_design(example1(0.3), self.design)
        self.sensor_cfg = tmp / "sensor-lease.json5"
        self.sensor_cfg.write_text(SENSOR_LEASE_JSON5)
        self.procs: list[ServiceProcess] = []
        self._runs = 0
        self._secure: dict[str, Path] | None = None
        self.spawn("router", etpo_command("router", "-l", f"tcp/0.0.0.0:{ROUTER_PORT}"), "router").wait_for_line(
            "listening on", timeout=30
        )

    def spawn(self, host: str, cmd: list[str], name: str) -> ServiceProcess:
        proc = ServiceProcess([*self.lab.exec_prefix(host), *cmd], name)
        self.procs.append(proc)
        return proc

    def secure_files(self) -> dict[str, Path]:
        """The shipped secure configurations (dev CA with the router host's addresses), and a
        second router on the router host that uses them (TLS, user/password, access control)."""
        if self._secure is None:
            sans = [f"IP:{self.lab.ROUTER_FOR_SENSOR}", f"IP:{self.lab.ROUTER_FOR_OBSERVER}"]
            self._secure = secure_configs(self.tmp / "pki", level="secure", sans=sans)
            cmd = etpo_command("router", "--cfg", str(self._secure["router"]), "-l", f"tls/0.0.0.0:{SECURE_PORT}")
            self.spawn("router", cmd, "secure router").wait_for_line("listening on", timeout=30)
        return self._secure

    def run(
        self,
        *,
        policy: str = "event",
        fault: str | None = None,
        secure: bool = False,
    ) -> ServiceRun:
        """Observer, estimate watcher, then the sensor; ``fault`` is drop, delay or cut;
        ``secure`` goes through the TLS + user/password + access-control router."""
        lab = self.lab
        self._runs += 1
        pid = f"lab-{self._runs}-{policy}-{fault or 'none'}{'-tls' if secure else ''}"
        observer_ep = f"tcp/{lab.ROUTER_FOR_OBSERVER}:{ROUTER_PORT}"
        sensor_ep = f"tcp/{lab.ROUTER_FOR_SENSOR}:{ROUTER_PORT}"
        observer_cfg: list[str] = []
        sensor_cfg = ["--cfg", str(self.sensor_cfg)] if fault == "cut" else []
        if secure:
            files = self.secure_files()
            observer_ep = f"tls/{lab.ROUTER_FOR_OBSERVER}:{SECURE_PORT}"
            sensor_ep = f"tls/{lab.ROUTER_FOR_SENSOR}:{SECURE_PORT}"
            observer_cfg = ["--cfg", str(files["observer"])]
            sensor_cfg = ["--cfg", str(files["sensor"])]
        if fault == "delay":
            sensor_ep = start_delay_proxy(lab, self.spawn, delay_ms=200)
        summaries = {role: self.tmp / f"{pid}-{role}.json" for role in ("sensor", "observer")}
        # No --until-end: after a cut the observer must stay to see the sensor come back.
        observer = self.spawn(
            "observer",
            etpo_command(
                "observer", str(self.design), "--plant-id", pid, *observer_cfg, "-m", "client", "-e", observer_ep,
                "--summary", str(summaries["observer"]),
            ),
            "observer",
        )  # fmt: skip
        watcher = self.spawn(
            "observer",
            [sys.executable, PROBE, "estimates", *observer_cfg, "-e", observer_ep, "--key", f"etpo/{pid}/estimate",
             "--count", "0", "--until-t", "10", "--timeout", "90"],
            "estimate watcher",
        )  # fmt: skip
        observer.wait_for_line("following ", timeout=60)
        watcher.wait_for_line("^ready", timeout=30)
        before = lab.counters("sensor")
        try:
            if fault == "drop":
                lab.drop_random(5)
            sensor = self.spawn(
                "sensor",
                etpo_command(
                    "sensor", str(self.design), "--plant-id", pid, "--policy", policy, "--period", str(PERIOD),
                    "--speed", str(SPEED), *sensor_cfg, "-m", "client", "-e", sensor_ep,
                    "--summary", str(summaries["sensor"]),
                ),
                "sensor",
            )  # fmt: skip
            if fault == "cut":
                sensor.wait_for_line("publishing ", timeout=60)
                time.sleep(1.0)
                lab.set_link(False)
                time.sleep(3.0)
                lab.set_link(True)
            assert sensor.wait(timeout=120) == 0, sensor.output
            link = lab.counters("sensor") - before
            watched = json.loads(watcher.wait_for_line(r"^\{", timeout=60).string)
        finally:
            dropped = lab.dropped_packets()
            lab.clear_drop()
            lab.set_link(True)
        assert observer.stop() == 0, observer.output
        return ServiceRun(
            pid,
            json.loads(summaries["sensor"].read_text()),
            json.loads(summaries["observer"].read_text()),
            link,
            watched["changes"],
            watched["last"],
            dropped,
        )

    def close(self) -> None:
        for proc in reversed(self.procs):
            proc.stop(timeout=10)


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceLab]:
    remove_stale()
    with NetLab() as net:
        lab = ServiceLab(net, tmp_path_factory.mktemp("multihost"))
        try:
            yield lab
        finally:
            lab.close()


@pytest.fixture(scope="module")
def undisturbed(services: ServiceLab) -> ServiceRun:
    return services.run(policy="event")


def assert_complete(run: ServiceRun) -> None:
    """Every sample the sensor sent was applied, in order, and the session ended guaranteed."""
    plant = run.plant
    assert plant["received"] == {"accepted": run.sensor["samples_sent"]}, plant
    assert plant["lost"] == 0 and plant["status"] == "ended", plant
    assert run.last[1:] == [10.0, "ended"], (run.last, run.changes)


def test_event_based_puts_fewer_bytes_on_the_sensor_link_than_periodic(
    services: ServiceLab, undisturbed: ServiceRun
) -> None:
    periodic = services.run(policy="periodic")
    event = undisturbed
    for run in (event, periodic):
        assert run.plant["received"] == {"accepted": run.sensor["samples_sent"]}
    n_event, n_periodic = event.sensor["samples_sent"], periodic.sensor["samples_sent"]
    assert n_periodic == round(10.0 / PERIOD) + 1
    assert n_event < n_periodic
    assert event.link.tx_bytes < periodic.link.tx_bytes
    assert event.link.tx_packets < periodic.link.tx_packets
    # What one more sample costs on the wire: its payload plus Zenoh, TCP, IP and Ethernet framing.
    payload = event.sensor["payload_bytes"] / n_event
    per_sample = (periodic.link.tx_bytes - event.link.tx_bytes) / (n_periodic - n_event)
    assert payload < per_sample < payload + 200, (payload, per_sample)
    rows = {
        "event": {"samples": n_event, **vars(event.link)},
        f"periodic {PERIOD:g} s": {"samples": n_periodic, **vars(periodic.link)},
        "per_sample_tx_bytes": per_sample,
        "payload_bytes_per_sample": payload,
        "offloads_disabled": services.lab.offloads_disabled,
    }
    print("\nsensor link, 10 s academic scenario:\n" + json.dumps(rows, indent=2))
    if report := os.environ.get("ETPO_MULTIHOST_REPORT"):
        Path(report).write_text(json.dumps(rows, indent=2) + "\n")


@pytest.mark.parametrize("fault", ["drop", "delay", "cut"])
def test_after_a_fault_on_the_sensor_link_the_estimate_equals_the_undisturbed_one(
    services: ServiceLab, undisturbed: ServiceRun, fault: str
) -> None:
    if fault == "drop" and shutil.which("nft") is None:
        pytest.skip("nft (nftables) is not installed")
    assert_complete(undisturbed)
    run = services.run(fault=fault)
    statuses = [label for _, _, label in run.changes]
    print(f"\n{fault}: observer status changes {run.changes}; link {run.link}; dropped {run.dropped}")
    assert_complete(run)
    assert run.plant["final"] == undisturbed.plant["final"]
    if fault == "drop":
        assert run.dropped > 0
    if fault == "cut":
        # The sensor vanished past its lease (stale), came back and was caught up (guaranteed).
        assert "stale" in statuses, statuses
        after = statuses[statuses.index("stale") :]
        assert "guaranteed" in after, statuses
    else:
        # TCP hides drop and delay: late samples, never a vanished sensor.
        assert "stale" not in statuses, statuses


def test_secured_across_hosts_the_estimate_equals_the_plain_one(services: ServiceLab, undisturbed: ServiceRun) -> None:
    """TLS, user/password and access control (the shipped router-secure and client configs)."""
    run = services.run(secure=True)
    assert_complete(run)
    assert run.plant["final"] == undisturbed.plant["final"]
    n = run.sensor["samples_sent"]
    assert n == undisturbed.sensor["samples_sent"]
    print(f"\nsecure: {n} samples, link {run.link} (plain: {undisturbed.link})")


# --- a real record across hosts ----------------------------------------------------------------


def test_the_record_replayed_across_hosts_equals_the_offline_replay(
    lab: NetLab, spawn: Callable[..., ServiceProcess], tmp_path: Path, tanks: tuple[Path, Path]
) -> None:
    """The cascaded-tanks record: ``etpo sensor --source replay`` in the sensor's namespace,
    ``etpo observer`` in the observer's, the router between them; the same transmissions and the
    same final bracket (to 1e-9) as ``etpo simulate --replay`` in this process."""
    record = example_plant("academic.toml").parent / "cascaded_tanks" / "estimation.csv"
    plant, design_path = tanks
    rec = load_record(record, RecordColumns("t_s", ("y_V",), ("u_V",)))
    offline = replay(
        load_design(design_path), list(record_readings(rec)), period=rec.period,
        uncertainty=load_plant_file(plant, warn=False).uncertainty, input_band=1.0,
    )  # fmt: skip
    assert offline.guaranteed and offline.output_coverage == 1.0
    start_router(lab, spawn)
    summaries = {role: tmp_path / f"{role}.json" for role in ("sensor", "observer")}
    observer = spawn(
        "observer",
        etpo_command(
            "observer", str(design_path), "-m", "client", "-e", f"tcp/{lab.ROUTER_FOR_OBSERVER}:{ROUTER_PORT}",
            "--summary", str(summaries["observer"]), "--until-end",
        ),
        "observer",
    )  # fmt: skip
    observer.wait_for_line("following ", timeout=60)
    sensor = spawn(
        "sensor",
        etpo_command(
            "sensor", str(design_path), "-m", "client", "-e", f"tcp/{lab.ROUTER_FOR_SENSOR}:{ROUTER_PORT}",
            "--source", "replay", str(record), "--plant-file", str(plant), "--speed", "0",
            "--summary", str(summaries["sensor"]),
        ),
        "sensor",
    )  # fmt: skip
    assert sensor.wait(timeout=120) == 0, sensor.output
    assert observer.wait(timeout=60) == 0, observer.output
    sent = json.loads(summaries["sensor"].read_text())
    plant_summary = json.loads(summaries["observer"].read_text())["plants"]["tanks"]
    assert sent["samples_sent"] == len(offline.events)
    assert plant_summary["received"] == {"accepted": len(offline.events)}, plant_summary
    assert plant_summary["status"] == "ended" and plant_summary["not_guaranteed_because"] == []
    final = plant_summary["final"]
    assert final["t"] == offline.t[-1]
    np.testing.assert_allclose(final["upper"], offline.upper[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(final["lower"], offline.lower[-1], rtol=0, atol=1e-9)
