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
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from netlab import NetLab, netns_unavailable_reason, remove_stale
from service_procs import ServiceProcess, etpo_command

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
    during: Callable[[], None] | None = None,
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
        during()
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

    def cut() -> None:
        time.sleep(0.5)
        lab.set_link(False)
        time.sleep(3.0)
        lab.set_link(True)

    report, elapsed = run_raw(lab, spawn, during=cut, lease_ms=lease_ms)
    assert report["received"] == list(range(RAW_COUNT))
    assert elapsed > 3.0
    expected_token = ["alive"] if lease_ms is None else ["alive", "gone", "alive"]
    assert report["token"] == expected_token
    print(f"\nraw cut 3 s, lease {lease_ms or 10000} ms: token {report['token']}, all samples in {elapsed:.2f} s")
