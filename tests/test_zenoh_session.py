"""Zenoh flags become the configuration the docs promise; bad values are one-line InputErrors."""

from __future__ import annotations

import argparse
import json
import logging
import socket
import time
from pathlib import Path

import pytest
from service_procs import free_port

from etpo.shared.errors import InputError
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
