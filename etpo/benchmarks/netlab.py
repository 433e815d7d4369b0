"""Three hosts on one machine: network namespaces joined by veth links, with faults.

Used by the multi-host tests (``tests/test_multihost.py``, through ``tests/netlab.py``) and by
``etpo bench packets``, which reads the sensor link's interface counters to measure bytes on the wire.

Topology (addresses from 198.18.0.0/15, the range RFC 2544 reserves for benchmarking, inside
namespaces this process creates; nothing leaves the machine)::

    sensor host                 router host                 observer host
    198.18.1.2/24  <-- veth --> 198.18.1.1 | 198.18.2.1 <-- veth --> 198.18.2.2/24

The sensor and observer hosts have no route to each other: whatever they exchange goes through
the router host. ``LINK`` is the sensor host's end of its link, the interface whose counters
measure what the sensor puts on the wire. Faults act on that link only: random drop with
nftables (both directions), the link cut and restored, and delay through a userspace proxy.

Everything is named ``etpo-<pid>-<n>-...`` and removed by :meth:`NetLab.close`, which is safe to
call twice; :func:`remove_stale` deletes what a crashed run of this module left behind.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "HOSTS",
    "Counters",
    "NetLab",
    "netns_unavailable_reason",
    "remove_stale",
]

HOSTS = ("router", "sensor", "observer")
_PREFIX = "etpo-"
_STALE = re.compile(rf"^{_PREFIX}(\d+)-\d+-(router|sensor|observer)$")
_serial = itertools.count()


def _run(cmd: Sequence[str], check: bool = True, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout, check=False)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc


def netns_unavailable_reason() -> str | None:
    """Why namespaces cannot be used here (not root, no iproute2, not permitted), or ``None``."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    probe = f"{_PREFIX}{os.getpid()}-probe"
    proc = _run(["ip", "netns", "add", probe], check=False)
    if proc.returncode != 0:
        return f"ip netns add is not permitted here: {proc.stderr.strip()}"
    _run(["ip", "netns", "del", probe], check=False)
    return None


def remove_stale() -> list[str]:
    """Delete namespaces of this module whose creating process is gone; returns their names."""
    removed = []
    for line in _run(["ip", "netns", "list"], check=False).stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = _STALE.match(name)
        if m and not os.path.exists(f"/proc/{m.group(1)}"):
            _run(["ip", "netns", "del", name], check=False)
            removed.append(name)
    return removed


@dataclass(frozen=True)
class Counters:
    """Interface counters of one link end (``/sys/class/net/IF/statistics``)."""

    tx_bytes: int
    tx_packets: int
    rx_bytes: int
    rx_packets: int

    def __sub__(self, other: Counters) -> Counters:
        return Counters(
            self.tx_bytes - other.tx_bytes,
            self.tx_packets - other.tx_packets,
            self.rx_bytes - other.rx_bytes,
            self.rx_packets - other.rx_packets,
        )

    @property
    def bytes(self) -> int:
        return self.tx_bytes + self.rx_bytes

    @property
    def packets(self) -> int:
        return self.tx_packets + self.rx_packets


class NetLab:
    """The three namespaces and two links; use as a context manager or call :meth:`close`."""

    ROUTER_FOR_SENSOR = "198.18.1.1"
    SENSOR = "198.18.1.2"
    ROUTER_FOR_OBSERVER = "198.18.2.1"
    OBSERVER = "198.18.2.2"
    #: The router's port on both of its addresses (each namespace has its own port space).
    ROUTER_PORT = 7447
    #: What ``etpo bench packets`` reports of this lab (the interface it shares with
    #: :class:`etpo.benchmarks.tcp_meter.LoopbackLab`): counters of the sensor link, in packets.
    wire_mode = "netns"
    count_unit = "packets"

    def __init__(self) -> None:
        tag = f"{os.getpid()}-{next(_serial)}"
        self.ns = {host: f"{_PREFIX}{tag}-{host}" for host in HOSTS}
        short = f"{os.getpid() % 100000:05d}{next(_serial) % 10}"
        # Interface names are at most 15 characters.
        self.sensor_if, self.sensor_peer = f"es{short}", f"er{short}"
        self.observer_if, self.observer_peer = f"eo{short}", f"eq{short}"
        self._nft_table: str | None = None
        self.offloads_disabled = False
        self._created: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        for ns in self.ns.values():
            _run(["ip", "netns", "add", ns])
            self._created.append(ns)
            _run(["ip", "-n", ns, "link", "set", "lo", "up"])
        r = self.ns["router"]
        for host, dev, peer, host_ip, router_ip in (
            ("sensor", self.sensor_if, self.sensor_peer, self.SENSOR, self.ROUTER_FOR_SENSOR),
            ("observer", self.observer_if, self.observer_peer, self.OBSERVER, self.ROUTER_FOR_OBSERVER),
        ):
            ns = self.ns[host]
            _run(["ip", "-n", ns, "link", "add", dev, "type", "veth", "peer", "name", peer, "netns", r])
            _run(["ip", "-n", ns, "addr", "add", f"{host_ip}/24", "dev", dev])
            _run(["ip", "-n", r, "addr", "add", f"{router_ip}/24", "dev", peer])
            _run(["ip", "-n", ns, "link", "set", dev, "up"])
            _run(["ip", "-n", r, "link", "set", peer, "up"])
        # veth merges TCP segments (TSO/GSO) into one counted packet; without offloads each
        # segment counts once, as on a real link.
        if shutil.which("ethtool"):
            ok = True
            for ns, dev in ((self.ns["sensor"], self.sensor_if), (r, self.sensor_peer)):
                ok &= self.exec_check(ns, ["ethtool", "-K", dev, "tso", "off", "gso", "off", "gro", "off"])
            self.offloads_disabled = ok
        self.wait_reachable()

    @property
    def wire_method(self) -> str:
        """What :meth:`counters` measures, for reports."""
        return "veth interface counters in network namespaces (sensor host's link, tx + rx)" + (
            "; TSO/GSO/GRO off" if self.offloads_disabled else "; offloads could not be disabled"
        )

    @property
    def router_listen(self) -> tuple[str, ...]:
        """Endpoints a router on the router host listens on: one per link."""
        return tuple(f"tcp/{a}:{self.ROUTER_PORT}" for a in (self.ROUTER_FOR_SENSOR, self.ROUTER_FOR_OBSERVER))

    def endpoint(self, host: str) -> str:
        """The router endpoint a client on ``host`` (sensor or observer) connects to."""
        addresses = {"sensor": self.ROUTER_FOR_SENSOR, "observer": self.ROUTER_FOR_OBSERVER}
        if host not in addresses:
            raise ValueError(f"no client endpoint for host {host!r} (expected 'sensor' or 'observer')")
        return f"tcp/{addresses[host]}:{self.ROUTER_PORT}"

    # --- running things inside ---------------------------------------------------------------

    def exec_prefix(self, host: str) -> list[str]:
        """Prefix a command with this to run it on ``host`` (``ip netns exec NS``)."""
        return ["ip", "netns", "exec", self.ns[host]]

    def exec_check(self, ns: str, cmd: Sequence[str]) -> bool:
        return _run(["ip", "netns", "exec", ns, *cmd], check=False).returncode == 0

    def ping(self, host: str, address: str, timeout_s: float = 1.0) -> bool:
        """One TCP connect attempt from ``host`` to ``address:9`` counts as reachable if refused."""
        code = (
            "import socket,sys\n"
            "s=socket.socket();s.settimeout(float(sys.argv[2]))\n"
            "try:\n s.connect((sys.argv[1],9))\nexcept ConnectionRefusedError:\n sys.exit(0)\n"
            "except OSError:\n sys.exit(1)\nsys.exit(0)\n"
        )
        cmd = [*self.exec_prefix(host), sys.executable, "-c", code, address, str(timeout_s)]
        return _run(cmd, check=False, timeout=timeout_s + 10).returncode == 0

    def wait_reachable(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        pairs = (("sensor", self.ROUTER_FOR_SENSOR), ("observer", self.ROUTER_FOR_OBSERVER))
        while True:
            missing = [(h, a) for h, a in pairs if not self.ping(h, a, 0.5)]
            if not missing:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"router host not reachable from {missing}")
            time.sleep(0.1)

    # --- measurements ------------------------------------------------------------------------

    def counters(self, host: str = "sensor") -> Counters:
        """The counters of ``host``'s link end, read from /sys/class/net inside its namespace."""
        dev = self.sensor_if if host == "sensor" else self.observer_if
        names = ("tx_bytes", "tx_packets", "rx_bytes", "rx_packets")
        paths = [f"/sys/class/net/{dev}/statistics/{n}" for n in names]
        out = _run([*self.exec_prefix(host), "cat", *paths]).stdout.split()
        return Counters(*(int(v) for v in out))

    # --- faults on the sensor link -----------------------------------------------------------

    def drop_random(self, one_in: int) -> None:
        """Drop one packet in ``one_in`` (at random) in both directions of the sensor link."""
        if shutil.which("nft") is None:
            raise RuntimeError("nft (nftables) is not installed")
        self.clear_drop()
        table = "etpo_fault"
        ns = self.ns["sensor"]
        script = (
            f"add table inet {table}\n"
            f"add chain inet {table} out {{ type filter hook output priority 0 ; }}\n"
            f"add chain inet {table} in {{ type filter hook input priority 0 ; }}\n"
            f'add rule inet {table} out oifname "{self.sensor_if}" numgen random mod {one_in} == 0 counter drop\n'
            f'add rule inet {table} in iifname "{self.sensor_if}" numgen random mod {one_in} == 0 counter drop\n'
        )
        proc = subprocess.run(
            [*self.exec_prefix("sensor"), "nft", "-f", "-"], input=script, capture_output=True, text=True, timeout=20
        )
        if proc.returncode != 0:
            raise RuntimeError(f"nft failed in {ns}: {proc.stderr.strip()}")
        self._nft_table = table

    def dropped_packets(self) -> int:
        """Packets the drop rules have discarded so far (nftables counters)."""
        if self._nft_table is None:
            return 0
        out = _run([*self.exec_prefix("sensor"), "nft", "list", "table", "inet", self._nft_table]).stdout
        return sum(int(n) for n in re.findall(r"counter packets (\d+)", out))

    def clear_drop(self) -> None:
        if self._nft_table is not None:
            _run([*self.exec_prefix("sensor"), "nft", "delete", "table", "inet", self._nft_table], check=False)
            self._nft_table = None

    def set_link(self, up: bool) -> None:
        """Cut (``up=False``) or restore the sensor link (its sensor-side end)."""
        _run(["ip", "-n", self.ns["sensor"], "link", "set", self.sensor_if, "up" if up else "down"])
        if up:
            self.wait_reachable()

    # --- cleanup -----------------------------------------------------------------------------

    def close(self) -> None:
        """Delete the namespaces (which deletes their veth ends and nftables tables). Idempotent."""
        while self._created:
            _run(["ip", "netns", "del", self._created.pop()], check=False)

    def __enter__(self) -> NetLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
