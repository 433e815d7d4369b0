"""Why a Zenoh session could not connect, in plain words: a pure reading of Zenoh's error text.

zenoh-python's ``ZError`` for a failed ``open`` says only ``Unable to connect to any of [...]``;
the cause of each endpoint's failure is in Zenoh's own log line ``Unable to connect to ENDPOINT!
CAUSE`` (see :mod:`etpo.shared.zenoh_probe`, which gets that line). :func:`explain` turns those
lines into one :class:`ConnectFailure` per endpoint: refused, unreachable, name not found, no
answer, TLS certificate problems (unknown CA, name mismatch, expired), authentication or protocol
mismatch, an endpoint protocol that the configuration or Zenoh does not offer. Failures that time
can fix (the router is not up yet, the network or DNS is still coming up, the clock of a device
without a real-time clock is not set yet) are *transient*: a service waits for them
(``--connect-retry``); the others are configuration mistakes, reported at once.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["ConnectFailure", "clean_zenoh_text", "describe", "explain"]

# Zenoh appends the Rust source location (" at /root/.cargo/.../x.rs:447.") to its messages.
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# One endpoint's line; "Unable to connect to any of [...]!" is the summary of all of them.
_ENDPOINT_LINE = re.compile(r"Unable to connect to (?!any of )(\S+?)! (.*)")
_NAME = re.compile(r'not valid for name "([^"]*)"')
_BAD_CERT = re.compile(r"invalid peer certificate: ([^:]+)")
_ALERT = re.compile(r"received fatal alert: (\w+)")
# The configuration's transport/link/protocols leaves the endpoint's protocol out.
_NOT_ALLOWED = re.compile(r"Unsupported protocol: (\w+)\. Supported protocols are: \[([^\]]*)\]")
# Zenoh has no such link at all (a typo, or a link not built into the wheel).
_NO_LINK = re.compile(r"Unicast not supported for (\S+) protocol")


@dataclass(frozen=True)
class ConnectFailure:
    """Why one endpoint could not be connected.

    Attributes
    ----------
    endpoint : str
        As Zenoh names it, e.g. ``tcp/127.0.0.1:7447``.
    kind : str
        ``refused``, ``unreachable``, ``dns``, ``timeout``, ``reset``, ``tls``, ``auth``,
        ``protocol`` or ``other``.
    reason : str
        Plain words for an operator, one line.
    transient : bool
        Whether waiting can fix it (the router or the network is not up yet).
    """

    endpoint: str
    kind: str
    reason: str
    transient: bool


def clean_zenoh_text(text: str) -> str:
    """Zenoh's text on one line, without Rust source locations and terminal colours."""
    return " ".join(_RUST_LOCATION.sub("", _ANSI.sub("", text)).split())


# (substring of the cause, kind, reason, transient), first match wins; each substring is one Zenoh
# (or OS) text captured from a real failed open (tests/data/zenoh_connect_failures.json).
_TRANSPORT: tuple[tuple[str, str, str, bool], ...] = (
    ("early eof", "protocol", "the router closed the connection during the handshake "
     "(does the endpoint's protocol, tcp/ or tls/, match the router's listener?)", False),
    ("Connection refused", "refused", "connection refused", True),
    ("No route to host", "unreachable", "no route to host", True),
    ("Network is unreachable", "unreachable", "network unreachable", True),
    ("Temporary failure in name resolution", "dns", "host name not resolved (DNS not answering yet)", True),
    ("failed to lookup address", "dns", "host name not found", True),
    ("deadline has elapsed", "timeout", "no answer (timed out: a firewall, or not a Zenoh endpoint?)", True),
    ("Connection reset by peer", "reset", "connection reset by the router", True),
)  # fmt: skip

# rustls' certificate errors, by the name or the words Zenoh quotes after "invalid peer certificate: ".
_CERT_PROBLEMS: tuple[tuple[str, str], ...] = (
    ("UnknownIssuer", "the router's certificate is not signed by the CA in root_ca_certificate (unknown CA)"),
    ("BadSignature", "the router's certificate is not signed by the CA in root_ca_certificate "
     "(bad signature: another CA of the same name?)"),
    ("Expired", "the router's certificate has expired (or this device's clock is wrong)"),
    ("certificate expired", "the router's certificate has expired (or this device's clock is wrong)"),
    ("not valid yet", "the router's certificate is not valid yet (is this device's clock set?)"),  # see _CLOCK
)  # fmt: skip
# TLS alerts the router sends when it rejects this device's certificate (mTLS).
_ALERTS = {
    "UnknownCA": "the router does not trust this device's certificate (unknown CA; check connect_certificate)",
    "CertificateRequired": "the router requires a client certificate (mTLS: set connect_certificate)",
}


#: Waiting for the clock: a device without a real-time clock boots in the past until NTP sets it.
_CLOCK = "not valid yet"


def _tls_reason(cause: str) -> str | None:
    if m := _NAME.search(cause):
        name = m.group(1)
        return f'the router\'s certificate is not valid for the name "{name}" (name mismatch; use a name in its SANs)'
    if m := _BAD_CERT.search(cause):
        problem = m.group(1)
        known = (why for key, why in _CERT_PROBLEMS if key in problem)
        return next(known, f"the router's certificate is invalid: {problem}")
    if m := _ALERT.search(cause):
        return _ALERTS.get(m.group(1), f"the router ended it with the alert {m.group(1)}")
    return None


def _protocol_reason(cause: str) -> str | None:
    if m := _NOT_ALLOWED.search(cause):
        allowed = [a.strip().lower() for a in m.group(2).split(",") if a.strip()]
        only = ", ".join(f"{a}/" for a in allowed) or "no"
        use = f": use {allowed[0]}/HOST:PORT" if allowed else ""
        return f"the configuration allows only {only} endpoints (transport/link/protocols), not {m.group(1)}/{use}"
    if m := _NO_LINK.search(cause):
        return f"Zenoh has no {m.group(1)}/ links (a typo? tcp/, tls/, udp/, quic/ and ws/ are)"
    return None


def _classify(endpoint: str, cause: str) -> ConnectFailure:
    protocol = _protocol_reason(cause)
    if protocol is not None:
        return ConnectFailure(endpoint, "protocol", protocol, False)
    tls = _tls_reason(cause)
    if tls is not None:
        return ConnectFailure(endpoint, "tls", f"TLS handshake failed: {tls}", _CLOCK in tls)
    if "Received a close message" in cause:
        # The router closed the Zenoh handshake: at OpenSyn it has checked the user/password.
        if "OpenSyn" in cause:
            why = "authentication failed: the router rejected the user/password"
        else:
            why = "authentication failed: the router ended the handshake (does it want a user/password not sent here?)"
        return ConnectFailure(endpoint, "auth", why, False)
    for needle, kind, reason, transient in _TRANSPORT:
        if needle in cause:
            return ConnectFailure(endpoint, kind, reason, transient)
    return ConnectFailure(endpoint, "other", cause or "unknown error", True)


def explain(log_text: str) -> list[ConnectFailure]:
    """One :class:`ConnectFailure` per endpoint named in Zenoh's log of a failed open.

    Parameters
    ----------
    log_text : str
        Zenoh's log (any level, colours or not); only its ``Unable to connect to ENDPOINT! CAUSE``
        lines are read, the last one per endpoint wins.

    Returns
    -------
    list of ConnectFailure
        In the order the endpoints first appear; empty if no such line is found.
    """
    found: dict[str, ConnectFailure] = {}
    for line in _ANSI.sub("", log_text).splitlines():
        m = _ENDPOINT_LINE.search(line)
        if m:
            found[m.group(1)] = _classify(m.group(1), clean_zenoh_text(m.group(2)))
    return list(found.values())


def describe(failures: list[ConnectFailure]) -> str:
    """``at ENDPOINT: REASON`` (several joined by ``;``), or ``""`` for none."""
    return "at " + "; ".join(f"{f.endpoint}: {f.reason}" for f in failures) if failures else ""
