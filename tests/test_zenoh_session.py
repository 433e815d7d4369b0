"""Zenoh flags become the configuration the docs promise; bad values are one-line InputErrors."""

from __future__ import annotations

import argparse
import json
import logging
import re
import socket
import time
from pathlib import Path

import pytest
from service_procs import free_port

from etpo.shared.errors import InputError
from etpo.shared.secure import secure_configs
from etpo.shared.zenoh_probe import probe_config
from etpo.shared.zenoh_session import (
    DEFAULT_CONNECT_RETRY,
    add_zenoh_arguments,
    config_from_args,
    connect_retry_from_args,
    open_session,
    zenoh_error_text,
)


def _conf(argv: list[str], *, router: bool = False):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, router=router)
    return config_from_args(p.parse_args(argv), mode="router" if router else None)


def _get(conf, key: str):
    return json.loads(conf.get_json(key))


def test_defaults_are_a_peer_listening_on_loopback_only() -> None:
    conf = _conf([])
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "listen/endpoints") == {"router": ["tcp/127.0.0.1:0"], "peer": ["tcp/127.0.0.1:0"]}
    assert _get(conf, "connect/endpoints") == []


def test_router_listens_on_7447_loopback_by_default() -> None:
    conf = _conf([], router=True)
    assert _get(conf, "mode") == "router"
    assert _get(conf, "listen/endpoints")["router"] == ["tcp/127.0.0.1:7447"]


def test_flags_set_mode_endpoints_and_scouting() -> None:
    conf = _conf(
        ["-m", "client", "-e", "tcp/127.0.0.1:7447", "-e", "tcp/10.0.0.2:7447", "-l", "tcp/0.0.0.0:0",
         "--no-multicast-scouting"]
    )  # fmt: skip
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert _get(conf, "listen/endpoints") == ["tcp/0.0.0.0:0"]
    assert _get(conf, "scouting/multicast/enabled") is False
    # A given endpoint must be reachable at start, in every mode, after a single attempt.
    assert _get(conf, "connect/exit_on_failure") == {"router": True, "peer": True, "client": True}
    assert _get(conf, "connect/timeout_ms") == {"router": 0, "peer": 0, "client": 0}


def test_a_cfg_file_is_the_base_and_flags_override_it(tmp_path: Path) -> None:
    cfg = tmp_path / "z.json5"
    cfg.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:1"]}, transport: {link: {tx: {lease: 999}}}}')
    conf = _conf(["--cfg", str(cfg), "-e", "tcp/127.0.0.1:2"])
    assert _get(conf, "mode") == "client"  # from the file: no -m given
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:2"]
    assert _get(conf, "transport/link/tx/lease") == 999


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["-e", "localhost:7447"], "is not an endpoint"),
        (["-l", ""], "is not an endpoint"),
        (["--cfg", "/no/such/file.json5"], "does not exist"),
    ],
)
def test_bad_values_are_input_errors(argv: list[str], message: str) -> None:
    with pytest.raises(InputError, match=message):
        _conf(argv)


def test_an_invalid_cfg_file_is_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.json5"
    cfg.write_text("{mode: peer,,,")
    with pytest.raises(InputError) as info:
        _conf(["--cfg", str(cfg)])
    text = str(info.value)
    assert "is invalid" in text and "\n" not in text and ".rs:" not in text


def test_zenoh_error_text_drops_the_rust_location() -> None:
    exc = RuntimeError("Unable to connect to any of [tcp/x]!  at /root/.cargo/git/x/orchestrator.rs:447.")
    assert zenoh_error_text(exc) == "Unable to connect to any of [tcp/x]!"


def test_connect_retry_defaults_to_30_s_and_is_validated() -> None:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    assert connect_retry_from_args(p.parse_args([])) == DEFAULT_CONNECT_RETRY == 30.0
    assert connect_retry_from_args(p.parse_args(["--connect-retry", "0"])) == 0.0
    for bad in ("-1", "nan", "inf", "100000"):
        with pytest.raises(InputError, match="--connect-retry must be between 0 and 86400 seconds"):
            connect_retry_from_args(p.parse_args(["--connect-retry", bad]))
    # Callers that build their own Namespace (benchmarks, tests) try once.
    assert connect_retry_from_args(argparse.Namespace()) == 0.0


def test_the_probe_tries_each_endpoint_once_without_listening_scouting_or_the_services_id(tmp_path: Path) -> None:
    cfg = tmp_path / "z.json5"
    cfg.write_text('{id: "aabbccdd", mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:1"], timeout_ms: -1}}')
    probe = json.loads(probe_config(_conf(["--cfg", str(cfg), "-l", "tcp/127.0.0.1:7447"])))
    assert probe["id"] is None and probe["mode"] == "peer"
    assert probe["connect"]["endpoints"] == ["tcp/127.0.0.1:1"]
    assert probe["connect"]["timeout_ms"] == {"router": 0, "peer": 0, "client": 0}
    assert probe["connect"]["exit_on_failure"] == {"router": True, "peer": True, "client": True}
    assert probe["listen"]["endpoints"] == [] and probe["scouting"]["multicast"]["enabled"] is False


def test_a_failure_that_is_not_about_connecting_is_not_waited_for() -> None:
    """A listen address in use: the probe (which does not listen) opens, so the error comes at once."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        conf = _conf(["-l", f"tcp/127.0.0.1:{busy.getsockname()[1]}", "--no-multicast-scouting"])
        start = time.monotonic()
        with pytest.raises(InputError, match=r"cannot open the test session: .*Address already in use") as info:
            open_session(conf, "test session", retry=30.0)
    assert time.monotonic() - start < 10 and ".rs:" not in str(info.value)


def test_a_refused_endpoint_is_waited_for_then_reported_in_plain_words(caplog: pytest.LogCaptureFixture) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = _conf(["-m", "client", "-e", endpoint, "--no-multicast-scouting"])
    start = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="etpo.zenoh"), pytest.raises(InputError) as info:
        open_session(conf, "test session", retry=1.0)
    assert 0.9 < time.monotonic() - start < 10
    assert str(info.value) == (
        f"cannot open the test session: the router at {endpoint}: connection refused (gave up after 1 s)"
    )
    # Whole seconds since the first attempt: 0 unless the machine is very loaded.
    (record,) = caplog.records
    assert record.getMessage() == f"waiting for the router at {endpoint}: connection refused (0 s of 1 s)"


def test_the_probe_gets_the_open_timeout_it_is_given() -> None:
    conf = _conf(["-m", "client", "-e", "tcp/127.0.0.1:1"])
    assert json.loads(probe_config(conf, 1.5))["transport"]["unicast"]["open_timeout"] == 1500
    assert json.loads(probe_config(conf))["transport"]["unicast"]["open_timeout"] == 10000  # Zenoh's default


def test_the_wait_on_a_silent_endpoint_ends_at_the_retry_deadline(silent_endpoint, caplog) -> None:
    conf = _conf(["-m", "client", "-e", silent_endpoint, "--no-multicast-scouting"])
    start = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="etpo.zenoh"), pytest.raises(InputError) as info:
        open_session(conf, "test session", retry=2.0)
    took = time.monotonic() - start
    assert 2.0 <= took < 4.0, took  # was 62 s: 20 s per attempt of Zenoh's open timeout and the probe's
    assert str(info.value) == (
        f"cannot open the test session: the router at {silent_endpoint}: no answer (timed out: a firewall, "
        "or not a Zenoh endpoint?) (gave up after 2 s)"
    )
    assert [r.getMessage() for r in caplog.records] == [
        f"waiting for the router at {silent_endpoint}: no answer yet (1 s of 2 s)"
    ]


def test_each_attempt_gets_the_time_left_shared_by_the_endpoints(silent_endpoint) -> None:
    """retry 0: one attempt of 3 s, split between two endpoints tried one after the other."""
    refused = f"tcp/127.0.0.1:{free_port()}"
    conf = _conf(["-m", "client", "-e", silent_endpoint, "-e", refused, "--no-multicast-scouting"])
    start = time.monotonic()
    with pytest.raises(InputError) as info:
        open_session(conf, "test session", retry=0.0)
    assert time.monotonic() - start < 9.0  # the old code took 20 s; generous for a loaded CI machine
    text = str(info.value)
    assert f"at {silent_endpoint}: no answer" in text and f"; {refused}: connection refused" in text
    assert _get(conf, "transport/unicast/open_timeout") == 1500


def test_the_configuration_s_open_timeout_bounds_each_attempt_and_the_time_left_too() -> None:
    """The counterpart: a wait of 30 s does not stretch Zenoh's own 10 s bound per attempt, nor 0 s its 2 s."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(_conf(["-l", endpoint, "--no-multicast-scouting"], router=True), "test router")
    try:
        conf = _conf(["-m", "client", "-e", endpoint, "--no-multicast-scouting"])
        open_session(conf, "test session", retry=30.0).close()
        assert _get(conf, "transport/unicast/open_timeout") == 10000
    finally:
        router.close()
    conf = _conf(["-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting"])
    conf.insert_json5("transport/unicast/open_timeout", "2000")
    with pytest.raises(InputError):
        open_session(conf, "test session", retry=0.0)
    assert _get(conf, "transport/unicast/open_timeout") == 2000
    conf = _conf(["-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting"])
    with pytest.raises(InputError):
        open_session(conf, "test session", retry=0.6)
    assert 500 <= _get(conf, "transport/unicast/open_timeout") <= 600


@pytest.fixture(scope="module")
def tls_only(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(secure_configs(tmp_path_factory.mktemp("ca"), level="tls")["sensor"])


def test_an_endpoint_the_configuration_rules_out_is_one_line_before_any_open(tls_only: str) -> None:
    with pytest.raises(InputError) as info:
        _conf(["--cfg", tls_only, "-e", "tcp/127.0.0.1:7447"])
    assert str(info.value) == (
        "the configuration allows only tls/ endpoints (transport/link/protocols), but -e gives "
        "tcp/127.0.0.1:7447: use tls/HOST:PORT"
    )
    with pytest.raises(InputError, match=re.escape("but -l gives tcp/127.0.0.1:0: use tls/HOST:PORT")):
        _conf(["--cfg", tls_only, "-e", "tls/127.0.0.1:7447", "-l", "tcp/127.0.0.1:0"])


def test_endpoints_the_configuration_allows_pass_the_check(tls_only: str) -> None:
    assert _get(_conf(["--cfg", tls_only, "-e", "tls/127.0.0.1:7447"]), "connect/endpoints") == ["tls/127.0.0.1:7447"]
    assert _get(_conf(["-e", "udp/127.0.0.1:7447"]), "connect/endpoints") == ["udp/127.0.0.1:7447"]  # no list: all
