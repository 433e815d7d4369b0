"""Zenoh's real connect errors become one plain line each (:mod:`etpo.shared.connect_errors`).

The texts in ``data/zenoh_connect_failures.json`` were captured from real failed opens on loopback
(each case says how); the process tests in ``test_boot_order.py`` check the live path as well.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from etpo.shared.connect_errors import ConnectFailure, clean_zenoh_text, describe, explain

CASES = json.loads((Path(__file__).parent / "data" / "zenoh_connect_failures.json").read_text())["cases"]

#: case -> (kind, words the reason must hold, transient)
EXPECTED = {
    "refused": ("refused", "connection refused", True),
    "dns": ("dns", "host name not found", True),
    "network_unreachable": ("unreachable", "network unreachable", True),
    "no_route_to_host": ("unreachable", "no route to host", True),
    "dns_not_answering": ("dns", "host name not resolved (DNS not answering yet)", True),
    "silent": ("timeout", "no answer (timed out", True),
    "reset": ("reset", "connection reset by the router", True),
    # Waited for: a device without a real-time clock boots in the past until NTP sets its clock.
    "tls_not_valid_yet": ("tls", "the router's certificate is not valid yet (is this device's clock set?)", True),
    "mtls_no_client_certificate": ("tls", "the router requires a client certificate (mTLS", False),
    "tls_unknown_ca": ("tls", "TLS handshake failed: the router's certificate is not signed by the CA", False),
    "tls_other_ca_of_the_same_name": ("tls", "not signed by the CA in root_ca_certificate (bad signature", False),
    "tls_name_mismatch": ("tls", 'not valid for the name "127.0.0.2" (name mismatch', False),
    "tls_expired": ("tls", "TLS handshake failed: the router's certificate has expired", False),
    "mtls_client_cert_of_other_ca": ("tls", "does not trust this device's certificate (unknown CA", False),
    "tcp_to_tls_listener": ("protocol", "closed the connection during the handshake", False),
    "wrong_password": ("auth", "authentication failed: the router rejected the user/password", False),
    "no_credentials": ("auth", "authentication failed: the router ended the handshake", False),
    # Configuration mistakes that no wait fixes: a tcp/ endpoint in a tls-only configuration, a protocol Zenoh lacks.
    "tcp_with_tls_only_config": (
        "protocol",
        "the configuration allows only tls/ endpoints (transport/link/protocols), not tcp/: use tls/HOST:PORT",
        False,
    ),
    "unknown_protocol": ("protocol", "Zenoh has no foo/ links", False),
}


def test_every_captured_case_has_an_expectation() -> None:
    assert sorted(CASES) == sorted(EXPECTED)


@pytest.mark.parametrize("case", sorted(EXPECTED))
def test_each_real_zenoh_error_gets_its_class_and_plain_words(case: str) -> None:
    kind, words, transient = EXPECTED[case]
    (failure,) = explain(CASES[case]["log"])
    assert (failure.kind, failure.transient) == (kind, transient)
    assert words in failure.reason
    assert failure.endpoint.startswith(("tcp/", "tls/", "foo/"))
    # One line, without Rust's source locations or its debug dumps.
    assert "\n" not in failure.reason and ".rs:" not in failure.reason and "TransportLinkUnicast" not in failure.reason


def test_the_endpoint_is_the_one_zenoh_names() -> None:
    (failure,) = explain(CASES["refused"]["log"])
    assert failure.endpoint == "tcp/127.0.0.1:40949"
    assert describe([failure]) == "at tcp/127.0.0.1:40949: connection refused"


def test_the_summary_line_alone_names_no_cause() -> None:
    """``Unable to connect to any of [...]`` (all a ZError says) is not mistaken for an endpoint's line."""
    summary = [line for line in CASES["refused"]["log"].splitlines() if "any of" in line]
    assert summary and explain("\n".join(summary)) == []
    assert describe([]) == ""


def test_several_endpoints_are_described_in_order_and_the_last_line_per_endpoint_wins() -> None:
    refused = next(line for line in CASES["refused"]["log"].splitlines() if "any of" not in line)
    dns = next(line for line in CASES["dns"]["log"].splitlines() if "any of" not in line)
    timeout = next(line for line in CASES["silent"]["log"].splitlines() if "any of" not in line)
    later = timeout.replace("tcp/127.0.0.1:54049", "tcp/127.0.0.1:40949")
    failures = explain("\n".join([refused, dns, later]))
    assert [f.endpoint for f in failures] == ["tcp/127.0.0.1:40949", "tcp/nosuchhost.invalid:7447"]
    assert [f.kind for f in failures] == ["timeout", "dns"]
    assert describe(failures).startswith("at tcp/127.0.0.1:40949: no answer")
    assert "; tcp/nosuchhost.invalid:7447: host name not found" in describe(failures)


def test_an_unknown_cause_is_kept_in_zenohs_words_and_waited_for() -> None:
    line = (
        "WARN zenoh::net::runtime::orchestrator: Unable to connect to quic/10.0.0.1:7447! something new  at /x/y.rs:9."
    )
    assert explain(line) == [ConnectFailure("quic/10.0.0.1:7447", "other", "something new", True)]


@pytest.mark.parametrize(
    ("real", "other", "reason"),
    [
        ("UnknownIssuer", "Revoked", "TLS handshake failed: the router's certificate is invalid: Revoked"),
        ("fatal alert: UnknownCA", "fatal alert: DecryptError", "the router ended it with the alert DecryptError"),
    ],
)
def test_certificate_problems_not_named_here_keep_rustls_name(real: str, other: str, reason: str) -> None:
    case = "tls_unknown_ca" if real == "UnknownIssuer" else "mtls_client_cert_of_other_ca"
    (failure,) = explain(CASES[case]["log"].replace(real, other))
    assert failure.kind == "tls" and not failure.transient and reason in failure.reason


def test_terminal_colours_are_ignored() -> None:
    coloured = CASES["tls_unknown_ca"]["log"].replace("WARN", "\x1b[33m WARN\x1b[0m")
    assert explain(coloured) == explain(CASES["tls_unknown_ca"]["log"])
    assert clean_zenoh_text("a\x1b[2m b  at /r/x.rs:1.\n c") == "a b c"
