"""TLS, mTLS, user/password and access control with the shipped configurations, on loopback.

A development CA (and a second, unrelated one) is made with :func:`make_dev_ca` (``etpo dev-ca``);
``etpo router --cfg deploy/zenoh/router-*.json5`` (rendered) runs as a separate process on a free
port; the clients are real zenoh-python sessions opened from the rendered client configurations.
The certificates themselves (chain, SANs, file modes, reuse, bad input) are checked without a
network in test_dev_ca.py.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from service_procs import ServiceProcess, etpo_command, free_port
from zenoh import ext

from etpo.resources import zenoh_templates
from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys
from etpo.shared.secure import LEVELS, make_dev_ca, secure_configs

pytestmark = pytest.mark.network

TEMPLATES = sorted(zenoh_templates().glob("*.json5"))
PLANT = PlantKeys.for_plant("tank-1")
OTHER_PLANT = PlantKeys.for_plant("tank-2")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The etpo development CA and an unrelated CA, each with certificates and configurations."""
    base = tmp_path_factory.mktemp("pki")
    # The sensor credential is issued for the plant named (issue 17: never every plant unless asked).
    return {
        "ca": make_dev_ca(base / "ca", plants=["tank-1"]),
        "other": make_dev_ca(base / "other-ca", plants=["tank-1"]),
    }


def client_config(path: Path, endpoint: str, **overrides: object) -> zenoh.Config:
    """A rendered client configuration pointed at ``endpoint``, with ``a/b/c`` -> value overrides."""
    conf = zenoh.Config.from_file(str(path))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def overrides(**kv: object) -> dict[str, object]:
    """Keyword arguments with ``__`` for ``/`` (``transport__auth__usrpwd__user``)."""
    return {k.replace("__", "/"): v for k, v in kv.items()}


def assert_refused(conf: zenoh.Config) -> None:
    start = time.monotonic()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        assert "Unable to connect" in str(exc)
        assert time.monotonic() - start < 10.0
        return
    session.close()
    pytest.fail("the router accepted a session it must refuse")


def assert_accepted(conf: zenoh.Config) -> None:
    zenoh.open(conf).close()


@pytest.fixture(scope="module")
def start_router(pki: dict[str, Path]) -> Iterator[Callable[[str], int]]:
    """``start_router(level)`` runs ``etpo router`` with router-LEVEL.json5; returns its TLS port."""
    running: dict[str, tuple[ServiceProcess, int]] = {}

    def start(level: str) -> int:
        if level not in running:
            port = free_port()
            cfg = pki["ca"] / "zenoh" / f"router-{level}.json5"
            proc = ServiceProcess(etpo_command("router", "--cfg", str(cfg), "-l", f"tls/127.0.0.1:{port}"), "router")
            running[level] = (proc, port)
            proc.wait_for_line(r"listening on", timeout=30)
        return running[level][1]

    try:
        yield start
    finally:
        for proc, _ in running.values():
            rc = proc.stop()
            assert rc == 0, f"router exited with {rc}:\n{proc.output}"


# --- the templates -----------------------------------------------------------------------------


def test_every_shipped_template_renders_to_a_valid_tls_only_config(pki: dict[str, Path]) -> None:
    assert {p.name for p in TEMPLATES} >= {
        "router-tls.json5",
        "router-mtls.json5",
        "router-secure.json5",
        "sensor.json5",
        "observer.json5",
        "sensor-secure.json5",
        "observer-secure.json5",
    }
    for template in TEMPLATES:
        rendered = pki["ca"] / "zenoh" / template.name
        text = rendered.read_text()
        assert "${" not in text, f"{rendered.name} has an unrendered placeholder"
        # Zenoh rejects unknown keys, so loading checks every key against the installed version.
        conf = zenoh.Config.from_file(str(rendered))
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
        side = "listen" if template.name.startswith("router") else "connect"
        endpoints = json.loads(conf.get_json(f"{side}/endpoints"))
        assert endpoints and all(e.startswith("tls/") for e in endpoints)
        for key in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate"):
            path = json.loads(conf.get_json(f"transport/link/tls/{key}"))
            assert path is None or Path(path).is_file(), f"{rendered.name}: {key} = {path} does not exist"


def test_secure_configs_names_the_files_of_each_level(tmp_path: Path) -> None:
    for level in LEVELS:
        files = secure_configs(tmp_path / "pki", level=level)
        assert set(files) == {"router", "sensor", "observer"}
        assert files["router"].name == f"router-{level}.json5"
        assert all(p.is_file() for p in files.values())
    with pytest.raises(InputError, match="unknown security level"):
        secure_configs(tmp_path / "pki", level="none")  # type: ignore[arg-type]


# --- refusals ----------------------------------------------------------------------------------


def test_tls_router_refuses_a_plain_tcp_client(pki: dict[str, Path], start_router: Callable[[str], int]) -> None:
    port = start_router("tls")
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    plain.insert_json5("scouting/multicast/enabled", "false")
    assert_refused(plain)
    # Same port, TLS: accepted (by IP and by name, both SANs of the router's certificate).
    assert_accepted(client_config(pki["ca"] / "zenoh" / "sensor.json5", f"tls/127.0.0.1:{port}"))
    assert_accepted(client_config(pki["ca"] / "zenoh" / "sensor.json5", f"tls/localhost:{port}"))


def test_client_refuses_a_router_whose_certificate_is_from_another_ca(
    pki: dict[str, Path], start_router: Callable[[str], int]
) -> None:
    port = start_router("tls")
    assert_refused(client_config(pki["other"] / "zenoh" / "sensor.json5", f"tls/127.0.0.1:{port}"))


def test_mtls_router_refuses_client_certificates_from_another_ca_or_none(
    pki: dict[str, Path], start_router: Callable[[str], int]
) -> None:
    port = start_router("mtls")
    endpoint = f"tls/127.0.0.1:{port}"
    sensor = pki["ca"] / "zenoh" / "sensor.json5"
    other = pki["other"]
    assert_refused(
        client_config(
            sensor,
            endpoint,
            **overrides(
                transport__link__tls__connect_certificate=str(other / "sensor.pem"),
                transport__link__tls__connect_private_key=str(other / "sensor-key.pem"),
            ),
        )
    )
    assert_refused(
        client_config(
            sensor,
            endpoint,
            **overrides(
                transport__link__tls__enable_mtls=False,
                transport__link__tls__connect_certificate=None,
                transport__link__tls__connect_private_key=None,
            ),
        )
    )
    assert_accepted(client_config(sensor, endpoint))


def test_secure_router_refuses_wrong_or_missing_credentials(
    pki: dict[str, Path], start_router: Callable[[str], int]
) -> None:
    port = start_router("secure")
    endpoint = f"tls/127.0.0.1:{port}"
    sensor = pki["ca"] / "zenoh" / "sensor-secure.json5"
    observer_pw = dict(line.split(":", 1) for line in (pki["ca"] / "usrpwd.txt").read_text().splitlines())["observer"]
    assert_refused(client_config(sensor, endpoint, **overrides(transport__auth__usrpwd__password="not-the-password")))
    # A valid password of another user is still wrong for this one.
    assert_refused(client_config(sensor, endpoint, **overrides(transport__auth__usrpwd__password=observer_pw)))
    assert_refused(client_config(sensor, endpoint, **overrides(transport__auth__usrpwd__user="intruder")))
    assert_refused(client_config(pki["ca"] / "zenoh" / "sensor.json5", endpoint))  # no credentials at all
    assert_accepted(client_config(sensor, endpoint))


# --- access control ----------------------------------------------------------------------------


class Collector:
    """Thread-safe (key, payload) list filled from a Zenoh callback."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, p in self.items]

    def key_list(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.items]

    def wait_for(self, predicate: Callable[[Collector], bool], timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.02)
        return predicate(self)


def test_acl_lets_only_the_sensor_publish_samples_and_only_the_observer_estimates(
    pki: dict[str, Path], start_router: Callable[[str], int]
) -> None:
    port = start_router("secure")
    endpoint = f"tls/127.0.0.1:{port}"
    zdir = pki["ca"] / "zenoh"
    sensor = zenoh.open(client_config(zdir / "sensor-secure.json5", endpoint))
    observer = zenoh.open(client_config(zdir / "observer-secure.json5", endpoint))
    # A third session (any authenticated user may read): what the rest of the network sees.
    watcher = zenoh.open(client_config(zdir / "observer-secure.json5", endpoint))
    entities: list = []
    try:
        seen_samples, seen_estimates, seen_alive, observer_local = Collector(), Collector(), Collector(), Collector()
        entities.append(
            ext.declare_advanced_subscriber(
                watcher,
                "etpo/*/y",
                seen_samples,
                history=ext.HistoryConfig(detect_late_publishers=True),
                recovery=ext.RecoveryConfig(heartbeat=True),
            )
        )
        entities.append(watcher.declare_subscriber("etpo/*/estimate", seen_estimates))
        entities.append(watcher.liveliness().declare_subscriber("etpo/*/sensor/alive", seen_alive, history=True))
        entities.append(observer.declare_subscriber(PLANT.samples, observer_local))
        publisher = ext.declare_advanced_publisher(
            sensor,
            PLANT.samples,
            cache=ext.CacheConfig(max_samples=16),
            sample_miss_detection=ext.MissDetectionConfig(heartbeat=0.5),
            publisher_detection=True,
        )
        entities.append(publisher)
        entities.append(sensor.liveliness().declare_token(PLANT.alive))
        assert seen_alive.wait_for(lambda c: PLANT.alive in c.key_list()), "the sensor's liveliness token was blocked"

        # Forgeries first, then the legitimate messages: once these arrived, the forgeries had time to.
        observer.put(PLANT.samples, b"forged sample")
        observer.put(OTHER_PLANT.samples, b"forged sample, other plant")
        sensor.put(OTHER_PLANT.samples, b"the tank-1 sensor credential writing tank-2")
        entities.append(observer.liveliness().declare_token(OTHER_PLANT.alive))
        sensor.put(PLANT.estimate, b"forged estimate")
        for i in range(3):
            publisher.put(b"sample %d" % i)
        observer.put(PLANT.estimate, b"estimate")

        assert seen_samples.wait_for(lambda c: len(c.items) >= 3), f"sensor samples blocked: {seen_samples.items}"
        assert seen_estimates.wait_for(lambda c: b"estimate" in c.payloads()), "observer estimate blocked"
        time.sleep(0.5)
        assert seen_samples.payloads() == [b"sample 0", b"sample 1", b"sample 2"]
        assert seen_estimates.payloads() == [b"estimate"]
        assert seen_alive.key_list() == [PLANT.alive]
        # The forged put did leave the observer's session (its own subscriber saw it locally):
        # the router dropped it.
        assert b"forged sample" in observer_local.payloads()

        # A late subscriber gets the sensor's cached samples: history queries and replies pass.
        late = Collector()
        entities.append(
            ext.declare_advanced_subscriber(
                observer, PLANT.samples, late, history=ext.HistoryConfig(detect_late_publishers=True)
            )
        )
        assert late.wait_for(lambda c: len(c.items) >= 3), f"history blocked: {late.items}"
        assert late.payloads() == [b"sample 0", b"sample 1", b"sample 2"]
    finally:
        # Advanced entities first, or closing the session can hang.
        for entity in reversed(entities):
            entity.undeclare()
        for session in (sensor, observer, watcher):
            session.close()


@pytest.mark.parametrize("plants", [["tank-a", "tank-b"], ["*"]], ids=["a-and-b", "every-plant"])
def test_a_credential_for_several_plants_writes_those_and_no_other(tmp_path: Path, plants: list[str]) -> None:
    """``etpo dev-ca --plant tank-a --plant tank-b``: its sensor credential publishes tank-a's and tank-b's
    samples, status and liveliness through the secure router, and nothing of tank-c (nor tank-a's estimates).
    The control, ``--plant '*'``, lets tank-c's through too."""
    a, b, c = (PlantKeys.for_plant(p) for p in ("tank-a", "tank-b", "tank-c"))
    written = (a, b) if plants != ["*"] else (a, b, c)
    zdir = make_dev_ca(tmp_path / "ca", plants=plants) / "zenoh"
    port = free_port()
    router = ServiceProcess(
        etpo_command("router", "--cfg", str(zdir / "router-secure.json5"), "-l", f"tls/127.0.0.1:{port}"), "router"
    )
    endpoint = f"tls/127.0.0.1:{port}"
    entities: list = []
    sessions: list[zenoh.Session] = []
    try:
        router.wait_for_line(r"listening on", timeout=30)
        sensor, watcher = (
            zenoh.open(client_config(zdir / f"{r}-secure.json5", endpoint)) for r in ("sensor", "observer")
        )
        sessions += [sensor, watcher]
        seen, alive = Collector(), Collector()
        entities.append(watcher.declare_subscriber("etpo/**", seen))
        entities.append(watcher.liveliness().declare_subscriber("etpo/*/sensor/alive", alive, history=True))
        time.sleep(0.3)  # the subscriptions reach the router
        for keys in (c, a, b):  # the refused plant first: once a and b arrived, c had time to
            entities.append(sensor.liveliness().declare_token(keys.alive))
            sensor.put(keys.status, f"status {keys.plant}".encode())
            sensor.put(keys.samples, f"sample {keys.plant}".encode())
        sensor.put(a.estimate, b"a sensor writing an estimate")
        assert alive.wait_for(lambda col: {a.alive, b.alive} <= set(col.key_list())), alive.items
        assert seen.wait_for(lambda col: len(col.items) >= 4), seen.items
        time.sleep(0.5)
        assert sorted(seen.items) == sorted(
            [(k.status, f"status {k.plant}".encode()) for k in written]
            + [(k.samples, f"sample {k.plant}".encode()) for k in written]
        )
        assert sorted(alive.key_list()) == sorted(k.alive for k in written)
    finally:
        for entity in reversed(entities):
            entity.undeclare()
        for session in sessions:
            session.close()
        # Not its exit code: a router stopped right after its clients left sometimes needs its 5 s guard.
        router.stop()


def test_peer_to_peer_over_mutual_tls_without_a_router(pki: dict[str, Path]) -> None:
    """The sensor listens as a peer, the observer connects to it: both prove their identity."""
    port = free_port()
    zdir = pki["ca"] / "zenoh"
    listener = client_config(zdir / "sensor.json5", "tls/127.0.0.1:1", mode="peer", **overrides(connect__endpoints=[]))
    # What `etpo sensor --cfg sensor.json5 -m peer -l tls/127.0.0.1:PORT` does.
    listener.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    sensor = zenoh.open(listener)
    try:
        endpoint = f"tls/127.0.0.1:{port}"
        # A peer whose certificate is from another CA is refused by the sensor.
        assert_refused(
            client_config(
                pki["other"] / "zenoh" / "observer.json5",
                endpoint,
                mode="peer",
                **overrides(
                    transport__link__tls__root_ca_certificate=str(pki["ca"] / "ca.pem"),
                    connect__exit_on_failure={"peer": True},
                    connect__timeout_ms={"peer": 3000},
                ),
            )
        )
        observer = zenoh.open(client_config(zdir / "observer.json5", endpoint, mode="peer"))
        try:
            got = Collector()
            subscriber = observer.declare_subscriber(PLANT.samples, got)
            deadline = time.monotonic() + 5
            while not got.items and time.monotonic() < deadline:
                sensor.put(PLANT.samples, b"peer sample")
                time.sleep(0.1)
            subscriber.undeclare()
            assert b"peer sample" in got.payloads()
        finally:
            observer.close()
    finally:
        sensor.close()
