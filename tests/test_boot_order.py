"""Boot order on an edge device: services started before their router wait for it (``--connect-retry``),
and every failure to connect is one plain line (real processes on loopback).

The TLS and password cases use the development certificates of :func:`etpo.shared.secure.secure_configs`.
"""

from __future__ import annotations

import json
import re
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from service_procs import ServiceProcess, etpo_command, free_port

from etpo.demo import example_design
from etpo.shared.design_file import save_design
from etpo.shared.secure import secure_configs

pytestmark = [pytest.mark.network]


@pytest.fixture(scope="module")
def design_path(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("design") / "academic.toml"
    save_design(example_design("academic"), path)
    return str(path)


def _run(*args: str, timeout: float = 60) -> tuple[subprocess.CompletedProcess[str], float]:
    """Run ``etpo ARGS`` to its end; the result and the wall seconds it took."""
    start = time.monotonic()
    res = subprocess.run(etpo_command(*args), capture_output=True, text=True, timeout=timeout)
    return res, time.monotonic() - start


def _assert_one_error_line(stderr: str, *words: str) -> str:
    """The last stderr line is the error, in plain words; nothing else on stderr is an error."""
    lines = stderr.strip().splitlines()
    errors = [ln for ln in lines if ": error: " in ln]
    assert errors == lines[-1:], stderr
    for bad in ("Traceback", ".rs:", "Single(", "TransportLinkUnicast"):
        assert bad not in stderr, stderr
    for w in words:
        assert w in lines[-1], stderr
    return lines[-1]


# -- waiting for the router ----------------------------------------------------------------------


def test_sensor_and_observer_started_2_s_before_their_router_wait_and_then_run(procs, design_path, tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    client = ["-m", "client", "-e", endpoint, "--no-multicast-scouting", "--connect-retry", "20"]
    observer = procs("observer", "observer", design_path, *client, "--until-end", "--summary", str(tmp_path / "o.json"))
    sensor = procs("sensor", "sensor", design_path, *client, "--speed", "0", "--summary", str(tmp_path / "s.json"))
    waiting = rf"waiting for the router at {re.escape(endpoint)}: connection refused \((\d+) s of 20 s\)"
    sensor.wait_for_line(waiting, 20)
    waiting_since = time.monotonic()
    observer.wait_for_line(waiting, 20)
    time.sleep(max(0.0, waiting_since + 2.0 - time.monotonic()))
    procs("router", "router", "-l", endpoint, "--no-multicast-scouting").wait_for_line("listening on", 30)
    assert sensor.wait(60) == 0, sensor.output
    assert observer.wait(60) == 0, observer.output
    sent = json.loads((tmp_path / "s.json").read_text())["samples_sent"]
    plant = json.loads((tmp_path / "o.json").read_text())["plants"]["academic"]
    assert sent > 0 and plant["received"]["accepted"] == sent and plant["lost"] == 0
    # About once a second while the router was away (2 s, plus the router's own start-up of ~1 s).
    seconds = [int(m.group(1)) for m in map(re.compile(waiting).search, sensor.lines) if m]
    assert 2 <= len(seconds) <= 8 and seconds == sorted(seconds), sensor.output


def test_a_service_gives_up_after_connect_retry_with_exit_2_and_one_plain_line(design_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    res, took = _run("sensor", design_path, "-m", "client", "-e", endpoint, "--connect-retry", "2")
    assert res.returncode == 2
    last = _assert_one_error_line(res.stderr, "cannot open the sensor's Zenoh session")
    prefix = f"etpo sensor: error: cannot open the sensor's Zenoh session: the router at {endpoint}: connection refused"
    assert re.fullmatch(re.escape(prefix) + r" \(gave up after [23] s\)", last), last
    # One line per attempt, once a second: at 0 and 1 s (seconds whole; a loaded machine may add one).
    at = re.escape(f"etpo sensor: warning: waiting for the router at {endpoint}: connection refused")
    waiting = re.compile(at + r" \((\d) s of 2 s\)")
    seconds = [int(m.group(1)) for line in res.stderr.splitlines() if (m := waiting.fullmatch(line))]
    assert len(seconds) == 2 and seconds[0] == 0 and seconds[1] in (1, 2), res.stderr
    assert len(res.stderr.strip().splitlines()) == 3, res.stderr
    assert 1.5 < took < 15


def test_connect_retry_0_tries_once(design_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    res, took = _run("observer", design_path, "-m", "client", "-e", endpoint, "--connect-retry", "0")
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"etpo observer: error: cannot open the observer's Zenoh session: the router at {endpoint}: connection refused"
    ]
    assert took < 10


_NO_ANSWER = "no answer (timed out: a firewall, or not a Zenoh endpoint?)"


def test_connect_retry_bounds_the_wait_on_an_endpoint_that_never_answers(design_path, silent_endpoint):
    """Issue 13: each attempt used to cost Zenoh's 10 s open timeout plus a 10 s probe (62 s for 2 s)."""
    client = ["-m", "client", "-e", silent_endpoint, "--no-multicast-scouting"]
    res, took = _run("sensor", design_path, *client, "--connect-retry", "2")
    assert res.returncode == 2
    last = _assert_one_error_line(res.stderr)
    prefix = f"etpo sensor: error: cannot open the sensor's Zenoh session: the router at {silent_endpoint}: "
    prefix += _NO_ANSWER
    assert re.fullmatch(re.escape(prefix) + r" \(gave up after [23] s\)", last), last
    # Said once a second while the open was in flight, with the true elapsed seconds.
    waiting = f"etpo sensor: warning: waiting for the router at {silent_endpoint}: no answer yet (1 s of 2 s)"
    assert res.stderr.strip().splitlines()[:-1] == [waiting], res.stderr
    assert 2.0 < took < 10.0, took


def test_a_longer_connect_retry_waits_longer_on_the_silent_endpoint(design_path, silent_endpoint):
    """The counterpart: the bound is --connect-retry itself, not a fixed short timeout."""
    client = ["-m", "client", "-e", silent_endpoint, "--no-multicast-scouting"]
    res, took = _run("observer", design_path, *client, "--connect-retry", "4")
    assert res.returncode == 2 and "(gave up after 4 s)" in res.stderr
    seconds = [int(s) for s in re.findall(r"no answer yet \((\d) s of 4 s\)", res.stderr)]
    assert seconds == [1, 2, 3], res.stderr
    assert 4.0 < took < 12.0, took


def test_connect_retry_0_on_the_silent_endpoint_is_one_short_attempt(design_path, silent_endpoint):
    res, took = _run("sensor", design_path, "-m", "client", "-e", silent_endpoint, "--connect-retry", "0")
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"etpo sensor: error: cannot open the sensor's Zenoh session: the router at {silent_endpoint}: {_NO_ANSWER}"
    ]
    assert took < 10.0, took  # one attempt of 3 s and its probe, plus the process's start-up


def test_a_bad_connect_retry_is_one_line(design_path):
    res, _ = _run("sensor", design_path, "--connect-retry", "-1")
    assert res.returncode == 2
    _assert_one_error_line(res.stderr, "--connect-retry must be between 0 and")


def test_a_name_that_does_not_resolve_is_waited_for_and_named(design_path):
    res, _ = _run("sensor", design_path, "-m", "client", "-e", "tcp/nosuchhost.invalid:7447", "--connect-retry", "1")
    assert res.returncode == 2
    _assert_one_error_line(res.stderr, "at tcp/nosuchhost.invalid:7447: host name not found (gave up after 1 s)")


def test_a_router_joining_another_router_waits_for_it_too(procs):
    peer = f"tcp/127.0.0.1:{free_port()}"
    router = procs("router", "router", "-l", f"tcp/127.0.0.1:{free_port()}", "-e", peer, "--connect-retry", "20")
    router.wait_for_line(rf"waiting for the router at {re.escape(peer)}: connection refused", 20)
    procs("other", "router", "-l", peer, "--no-multicast-scouting").wait_for_line("listening on", 30)
    router.wait_for_line("listening on", 20)


# -- TLS and passwords: configuration mistakes end the wait at once ------------------------------


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Path]]:
    base = tmp_path_factory.mktemp("pki")
    return {
        "tls": secure_configs(base / "ca", level="tls"),
        "secure": secure_configs(base / "ca", level="secure"),
        "other": secure_configs(base / "other-ca", level="tls"),
    }


@pytest.fixture(scope="module")
def secured_router(pki) -> Iterator[Callable[[str], str]]:
    """``endpoint(level)``: a router of that level (``tls`` or ``secure``) running on a free TLS port."""
    running: dict[str, tuple[ServiceProcess, str]] = {}

    def endpoint(level: str) -> str:
        if level not in running:
            ep = f"tls/127.0.0.1:{free_port()}"
            proc = ServiceProcess(etpo_command("router", "--cfg", str(pki[level]["router"]), "-l", ep), "router")
            running[level] = (proc, ep)
            proc.wait_for_line("listening on", 30)
        return running[level][1]

    yield endpoint
    for proc, _ in running.values():
        proc.stop()


def _sensor_with(cfg: Path, endpoint: str, design_path: str) -> tuple[subprocess.CompletedProcess[str], float]:
    return _run("sensor", design_path, "--cfg", str(cfg), "-e", endpoint, "--connect-retry", "30", "--speed", "0")


def test_the_right_certificates_connect(pki, secured_router, design_path):
    """The counterpart of the failures below: the same router accepts its own CA's sensor."""
    res, _ = _sensor_with(pki["tls"]["sensor"], secured_router("tls"), design_path)
    assert res.returncode == 0, res.stderr


def test_a_router_certificate_of_another_ca_fails_at_once_naming_the_unknown_ca(pki, secured_router, design_path):
    endpoint = secured_router("tls")
    res, took = _sensor_with(pki["other"]["sensor"], endpoint, design_path)
    assert res.returncode == 2
    # "(unknown CA)", or "(bad signature: ...)" when both dev CAs were made in the same second (same name).
    _assert_one_error_line(
        res.stderr,
        f"at {endpoint}: TLS handshake failed: the router's certificate is not signed by the CA in root_ca_certificate",
    )
    assert "waiting for" not in res.stderr and took < 15  # not the 30 s of --connect-retry


def test_a_wrong_password_fails_at_once_as_authentication_failed(pki, secured_router, design_path, tmp_path):
    conf = zenoh.Config.from_file(str(pki["secure"]["sensor"]))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps("not-the-password"))
    wrong = tmp_path / "sensor-wrong-password.json5"
    wrong.write_text(str(conf))
    endpoint = secured_router("secure")
    res, took = _sensor_with(wrong, endpoint, design_path)
    assert res.returncode == 2
    _assert_one_error_line(res.stderr, f"at {endpoint}: authentication failed: the router rejected the user/password")
    assert "waiting for" not in res.stderr and took < 15
    assert "not-the-password" not in res.stderr


@pytest.fixture(scope="module")
def dev_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``zenoh/`` directory of ``etpo dev-ca`` (tls-only configurations: ``transport/link/protocols``)."""
    out = tmp_path_factory.mktemp("dev-ca")
    res, _ = _run("dev-ca", "--plant", "*", str(out))
    assert res.returncode == 0, res.stderr
    return out / "zenoh"


def test_a_tcp_endpoint_with_a_tls_only_config_is_one_plain_line_at_once(dev_ca, design_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = str(dev_ca / "sensor-secure.json5")
    res, took = _run("sensor", design_path, "--cfg", cfg, "-m", "client", "-e", endpoint, "--connect-retry", "30")
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "etpo sensor: error: the configuration allows only tls/ endpoints (transport/link/protocols), "
        f"but -e gives {endpoint}: use tls/HOST:PORT"
    ]
    assert took < 10  # not the 30 s of --connect-retry


def test_a_tcp_endpoint_in_the_tls_only_file_itself_is_named_there(dev_ca, design_path, tmp_path):
    cfg = tmp_path / "sensor-tcp.json5"
    cfg.write_text((dev_ca / "sensor.json5").read_text().replace('"tls/router:7447"', '"tcp/127.0.0.1:7447"'))
    res, _ = _run("sensor", design_path, "--cfg", str(cfg), "--connect-retry", "30")
    assert res.returncode == 2
    _assert_one_error_line(res.stderr, f"but connect/endpoints in {cfg} gives tcp/127.0.0.1:7447: use tls/HOST:PORT")


def test_a_tls_endpoint_with_the_tls_only_config_passes_the_check_and_is_waited_for(dev_ca, design_path):
    """The counterpart: the protocol check does not reject the endpoints the configuration allows."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    cfg = str(dev_ca / "sensor-secure.json5")
    res, _ = _run("sensor", design_path, "--cfg", cfg, "-e", endpoint, "--connect-retry", "1")
    assert res.returncode == 2
    assert f"waiting for the router at {endpoint}: connection refused" in res.stderr
    _assert_one_error_line(res.stderr, "connection refused (gave up after 1 s)")


def test_the_raw_zenoh_text_is_there_at_log_level_debug(pki, secured_router, design_path):
    endpoint = secured_router("tls")
    res, _ = _run("sensor", design_path, "--cfg", str(pki["other"]["sensor"]), "-e", endpoint, "--log-level", "debug")
    assert res.returncode == 2
    assert "Can not create a new TLS link" in res.stderr and "invalid peer certificate: " in res.stderr
    assert "zenoh.open failed: Unable to connect to any of" in res.stderr


# -- log flags in real processes -----------------------------------------------------------------


def test_the_router_logs_json_lines(procs):
    router = procs("router", "router", "-l", f"tcp/127.0.0.1:{free_port()}", "--log-format", "json")
    router.wait_for_line("listening on", 30)
    assert router.stop() == 0
    records = [json.loads(line) for line in router.lines if line.strip()]
    assert [r["message"].split(" ", 1)[1][:12] for r in records[:1]] == ["listening on"]
    assert records[-1]["message"] == "stopped"
    assert {r["service"] for r in records} == {"router"} and {r["level"] for r in records} == {"info"}


def test_json_waiting_lines_and_the_final_error_name_the_service_and_plant(design_path):
    args = ["-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}", "--connect-retry", "1", "--log-format", "json"]
    res, _ = _run("sensor", design_path, *args, "--plant-id", "pump-7")
    assert res.returncode == 2
    waiting, last = [json.loads(line) for line in res.stderr.strip().splitlines()]
    assert (waiting["service"], waiting["plant"], waiting["level"]) == ("sensor", "pump-7", "warning")
    assert waiting["message"].startswith("waiting for the router at tcp/127.0.0.1:")
    assert (last["service"], last["plant"], last["level"]) == ("sensor", "pump-7", "error")
    assert last["message"].startswith("cannot open the sensor's Zenoh session: the router at tcp/127.0.0.1:")


@pytest.mark.parametrize(
    "case",
    ["no such design", "usage error", "refused, waited for", "silent endpoint", "tls-only config"],
)
def test_every_stderr_line_of_a_failed_json_sensor_run_is_json(case, design_path, silent_endpoint, dev_ca):
    """Issue 13: fleet operators collect the services' stderr as JSON; the fatal line was plain text."""
    client = ["-m", "client", "--no-multicast-scouting", "--connect-retry", "1"]
    argv = {
        "no such design": ["nosuch.toml"],
        "usage error": [design_path, "--speed", "fast"],
        "refused, waited for": [design_path, *client, "-e", f"tcp/127.0.0.1:{free_port()}"],
        "silent endpoint": [design_path, *client, "-e", silent_endpoint],
        "tls-only config": [design_path, *client, "--cfg", str(dev_ca / "sensor.json5"), "-e", "tcp/127.0.0.1:7447"],
    }[case]
    res, _ = _run("sensor", *argv, "--log-format", "json")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    records = [json.loads(line) for line in lines]  # fails on any line that is not JSON
    assert records and records[-1]["level"] == "error" and records[-1]["service"] == "sensor", res.stderr
    assert all(r["level"] != "error" for r in records[:-1]), res.stderr
    # The same run without --log-format json keeps the text line.
    text, _ = _run("sensor", *argv)
    assert text.returncode == 2
    assert text.stderr.strip().splitlines()[-1] == f"etpo sensor: error: {records[-1]['message']}"


@pytest.mark.parametrize("flags", [["--log-level", "trace"], ["--log-format", "xml"]])
def test_an_unknown_log_level_or_format_is_one_usage_line(flags: list[str]):
    res, _ = _run("router", *flags)
    assert res.returncode == 2
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("etpo router: error: argument --log-") and "invalid choice" in line


def test_log_level_error_hides_the_waiting_lines_but_not_the_error(design_path):
    args = ["-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}", "--connect-retry", "1", "--log-level", "error"]
    res, _ = _run("observer", design_path, *args)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "connection refused (gave up after 1 s)" in res.stderr
