"""The development CA (``etpo dev-ca``, :func:`make_dev_ca`) without a network.

Chains are checked with cryptography's X.509 path validation (the same checks a TLS stack
makes: signature, validity, key usages, the name asked for among the SANs), each against a
case that must fail it: another CA, a name not in the SANs. The Zenoh-level checks (a real
router accepting and refusing these certificates) are in test_security.py.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

from etpo.cli import main
from etpo.shared.dev_certs import BACKDATE, ROLES, VALIDITY, build_ca, build_leaf, cert_pem, key_pem, new_key, role_sans
from etpo.shared.errors import InputError
from etpo.shared.secure import make_dev_ca
from etpo.shared.zenoh_templates import format_usrpwd, parse_usrpwd, render_template

EXTRA = ["IP:198.18.0.1", "DNS:router.example.org", "IP:2001:db8::7"]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("devca")
    return {"ca": make_dev_ca(base / "ca", sans=EXTRA), "other": make_dev_ca(base / "other")}


def load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def verify_server(ca: Path, cert: Path, name: x509.DNSName | x509.IPAddress) -> None:
    """Validate ``cert`` as a TLS server certificate for ``name`` under the CA in ``ca`` (raises if not)."""
    verifier = PolicyBuilder().store(Store([load(ca / "ca.pem")])).build_server_verifier(name)
    verifier.verify(load(cert), [])


def verify_client(ca: Path, cert: Path) -> None:
    """Validate ``cert`` as a TLS client certificate under the CA in ``ca`` (raises if not)."""
    PolicyBuilder().store(Store([load(ca / "ca.pem")])).build_client_verifier().verify(load(cert), [])


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# --- the chain -----------------------------------------------------------------------------------


@pytest.mark.parametrize("role", ROLES)
def test_every_certificate_verifies_as_server_for_each_san_and_as_client(pki: dict[str, Path], role: str) -> None:
    ca = pki["ca"]
    names = [
        x509.DNSName("localhost"),
        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
        x509.IPAddress(ipaddress.ip_address("::1")),
        x509.DNSName(role),
        x509.DNSName(f"etpo-{role}"),
        x509.IPAddress(ipaddress.ip_address("198.18.0.1")),
        x509.DNSName("router.example.org"),
        x509.IPAddress(ipaddress.ip_address("2001:db8::7")),
    ]
    for name in names:
        verify_server(ca, ca / f"{role}.pem", name)
    verify_client(ca, ca / f"{role}.pem")
    cert = load(ca / f"{role}.pem")
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f"etpo-{role}"
    assert cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(
        x509.DNSName
    ) == ["localhost", role, f"etpo-{role}", "router.example.org"]


def test_a_certificate_of_another_ca_or_for_another_name_does_not_verify(pki: dict[str, Path]) -> None:
    with pytest.raises(VerificationError):
        verify_server(pki["ca"], pki["other"] / "router.pem", x509.DNSName("localhost"))
    with pytest.raises(VerificationError):
        verify_client(pki["ca"], pki["other"] / "sensor.pem")
    # The extra SANs were given to one CA only, and no certificate names a host it was not made for.
    with pytest.raises(VerificationError):
        verify_server(pki["other"], pki["other"] / "router.pem", x509.IPAddress(ipaddress.ip_address("198.18.0.1")))
    with pytest.raises(VerificationError):
        verify_server(pki["ca"], pki["ca"] / "router.pem", x509.DNSName("intruder.example.org"))
    # A leaf cannot act as a CA (CA:FALSE, no keyCertSign): a certificate signed with the sensor's key is refused.
    sensor_cert = load(pki["ca"] / "sensor.pem")
    sensor_key = serialization.load_pem_private_key((pki["ca"] / "sensor-key.pem").read_bytes(), password=None)
    now = dt.datetime.now(dt.UTC)
    forged = build_leaf("intruder", new_key(), sensor_cert, sensor_key, role_sans("intruder"), now)
    verifier = (
        PolicyBuilder().store(Store([load(pki["ca"] / "ca.pem")])).build_server_verifier(x509.DNSName("intruder"))
    )
    with pytest.raises(VerificationError):
        verifier.verify(forged, [sensor_cert])


def test_the_ca_and_leaves_have_the_dev_ca_profile(pki: dict[str, Path]) -> None:
    ca = load(pki["ca"] / "ca.pem")
    assert ca.public_key().curve.name == "secp256r1"
    assert ca.signature_hash_algorithm.name == "sha256"
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and bc.value.ca and bc.value.path_length == 0
    ku = ca.extensions.get_extension_for_class(x509.KeyUsage)
    assert ku.critical and ku.value.key_cert_sign and ku.value.crl_sign and not ku.value.digital_signature
    assert ca.not_valid_after_utc - ca.not_valid_before_utc == VALIDITY + BACKDATE
    assert ca.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value.startswith("etpo development CA ")
    for role in ROLES:
        leaf = load(pki["ca"] / f"{role}.pem")
        assert leaf.issuer == ca.subject
        bc = leaf.extensions.get_extension_for_class(x509.BasicConstraints)
        assert bc.critical and not bc.value.ca
        ku = leaf.extensions.get_extension_for_class(x509.KeyUsage)
        assert ku.critical and ku.value.digital_signature and not ku.value.key_cert_sign
        eku = leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        aki = leaf.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value.key_identifier
        assert aki == ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value.digest


def test_a_leaf_never_outlives_its_ca() -> None:
    now = dt.datetime(2030, 1, 1, tzinfo=dt.UTC)
    ca_key = new_key()
    ca = build_ca(ca_key, now - dt.timedelta(days=800))  # 25 days left
    leaf = build_leaf("router", new_key(), ca, ca_key, role_sans("router"), now)
    assert leaf.not_valid_after_utc == ca.not_valid_after_utc
    fresh = build_leaf("router", new_key(), build_ca(ca_key, now), ca_key, role_sans("router"), now)
    assert fresh.not_valid_after_utc == now + VALIDITY


# --- files, modes, reuse -------------------------------------------------------------------------


def test_keys_passwords_and_rendered_configs_are_0600_certificates_0644(tmp_path: Path) -> None:
    # Even with a permissive umask, and over files that were world-readable before.
    out = tmp_path / "ca"
    out.mkdir()
    (out / "router-key.pem").write_text("old")
    os.chmod(out / "router-key.pem", 0o666)
    old_umask = os.umask(0)
    try:
        make_dev_ca(out)
    finally:
        os.umask(old_umask)
    secrets = ["ca-key.pem", *(f"{r}-key.pem" for r in ROLES), "usrpwd.txt"]
    secrets += [f"zenoh/{p.name}" for p in (out / "zenoh").glob("*.json5")]
    assert len(secrets) >= 5 + 7
    for name in secrets:
        assert mode(out / name) == 0o600, name
    for name in ["ca.pem", *(f"{r}.pem" for r in ROLES)]:
        assert mode(out / name) == 0o644, name
    assert (out / "router-key.pem").read_text().startswith("-----BEGIN PRIVATE KEY-----")
    assert not [p for p in out.rglob(".*.tmp")], "a temporary file was left behind"


def test_the_ca_and_the_passwords_are_kept_across_runs_and_new_sans_added(tmp_path: Path) -> None:
    out = make_dev_ca(tmp_path / "ca")
    ca_before, pw_before = (out / "ca.pem").read_bytes(), (out / "usrpwd.txt").read_text()
    users = parse_usrpwd(pw_before)
    assert list(users) == ["sensor", "observer"]
    assert all(len(pw) == 32 and int(pw, 16) >= 0 for pw in users.values())
    assert users["sensor"] != users["observer"]
    router_before = (out / "router.pem").read_bytes()

    make_dev_ca(out, sans=["IP:198.18.0.1"], plants=["tank-1"])
    assert (out / "ca.pem").read_bytes() == ca_before
    assert (out / "usrpwd.txt").read_text() == pw_before
    assert (out / "router.pem").read_bytes() != router_before  # issued anew, by the same CA
    verify_server(out, out / "router.pem", x509.IPAddress(ipaddress.ip_address("198.18.0.1")))
    assert '"etpo/tank-1/y"' in (out / "zenoh" / "router-secure.json5").read_text()
    assert users["sensor"] in (out / "zenoh" / "sensor-secure.json5").read_text()


def test_missing_passwords_are_made_and_other_users_kept(tmp_path: Path) -> None:
    out = tmp_path / "ca"
    out.mkdir()
    (out / "usrpwd.txt").write_text("sensor:keepme\nsensor-tank-1:hers\n")
    make_dev_ca(out)
    users = parse_usrpwd((out / "usrpwd.txt").read_text())
    assert users["sensor"] == "keepme" and users["sensor-tank-1"] == "hers"
    assert len(users["observer"]) == 32
    # Without the file, new passwords (the break case of "kept").
    (out / "usrpwd.txt").unlink()
    make_dev_ca(out)
    assert parse_usrpwd((out / "usrpwd.txt").read_text())["sensor"] != "keepme"


def test_config_certs_dir_is_written_into_the_configurations_escaped(tmp_path: Path) -> None:
    certs_dir = '/etc/etpo/certs "quoted" \\ dir'
    out = make_dev_ca(tmp_path / "ca", config_certs_dir=certs_dir)
    conf = zenoh.Config.from_file(str(out / "zenoh" / "sensor.json5"))
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == f"{certs_dir}/ca.pem"
    default = make_dev_ca(tmp_path / "ca2")
    conf = zenoh.Config.from_file(str(default / "zenoh" / "router-tls.json5"))
    assert json.loads(conf.get_json("transport/link/tls/listen_certificate")) == str(default / "router.pem")


# --- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sans": ["198.18.0.1"]}, "must start with IP: or DNS:"),
        ({"sans": ["URI:http://x"]}, "must start with IP: or DNS:"),
        ({"sans": ["IP:198.18.0.300"]}, "is not an IPv4 or IPv6 address"),
        ({"sans": ["DNS:bad name"]}, "is not a host name"),
        ({"sans": ["DNS:-x.example"]}, "is not a host name"),
        ({"plants": ["a/b"]}, "invalid plant id"),
        ({"plants": [""]}, "invalid plant id"),
    ],
)
def test_bad_arguments_are_one_line_errors_before_anything_is_written(
    tmp_path: Path, kwargs: dict, message: str
) -> None:
    with pytest.raises(InputError, match=message):
        make_dev_ca(tmp_path / "ca", **kwargs)
    assert not (tmp_path / "ca").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["dev-ca", "--plant", "tank-1", "OUT", "198.18.0.1"], "SAN '198.18.0.1' must start with IP: or DNS:"),
        (["dev-ca", "--plant", "a/b", "OUT"], "invalid plant id 'a/b'"),
        (["dev-ca", "--plant", "tank-1", "--plant", "a/b", "OUT"], "invalid plant id 'a/b'"),
        (["dev-ca", "--plant", "tank-1", "--plant", "*", "OUT"], "--plant '*' (every plant) stands alone"),
    ],
)
def test_the_command_reports_bad_arguments_in_one_line_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("etpo dev-ca: error: ") and message in err
    assert not (tmp_path / "out").exists()


def test_the_command_writes_everything_with_its_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert (
        main(["dev-ca", "--config-certs-dir", "/etc/etpo/certs", "--plant", "tank-1", str(out), "DNS:r.example"]) == 0
    )
    assert "extra SANs: DNS:r.example" in capsys.readouterr().out
    verify_server(out, out / "router.pem", x509.DNSName("r.example"))
    rendered = (out / "zenoh" / "router-secure.json5").read_text()
    assert '"/etc/etpo/certs/router.pem"' in rendered and '"etpo/tank-1/y"' in rendered


def test_an_unusable_existing_ca_is_a_one_line_error(tmp_path: Path) -> None:
    out = make_dev_ca(tmp_path / "ca")
    other = make_dev_ca(tmp_path / "other")
    # The key of another CA.
    (out / "ca-key.pem").write_bytes((other / "ca-key.pem").read_bytes())
    with pytest.raises(InputError, match="is not the key of"):
        make_dev_ca(out)
    # A certificate that is not a CA.
    (out / "ca-key.pem").write_bytes((out / "router-key.pem").read_bytes())
    (out / "ca.pem").write_bytes((out / "router.pem").read_bytes())
    with pytest.raises(InputError, match="is not a CA certificate"):
        make_dev_ca(out)
    # Garbage.
    (out / "ca.pem").write_text("not a certificate")
    with pytest.raises(InputError, match=r"ca\.pem is not a PEM certificate"):
        make_dev_ca(out)
    # A CA whose key was not copied along: never silently replaced.
    (other / "ca-key.pem").unlink()
    ca_before = (other / "ca.pem").read_bytes()
    with pytest.raises(InputError, match=r"has ca\.pem but no ca-key\.pem"):
        make_dev_ca(other)
    assert (other / "ca.pem").read_bytes() == ca_before


def test_an_outdir_that_is_a_file_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "taken").write_text("a file")
    with pytest.raises(InputError, match=r"cannot write the development CA to .*taken: .*\(.*taken.*\)"):
        make_dev_ca(tmp_path / "taken")


def test_an_expired_ca_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "ca"
    out.mkdir()
    key = new_key()
    expired = build_ca(key, dt.datetime.now(dt.UTC) - VALIDITY - dt.timedelta(days=1))
    (out / "ca.pem").write_bytes(cert_pem(expired))
    (out / "ca-key.pem").write_bytes(key_pem(key))
    with pytest.raises(InputError, match="expired on"):
        make_dev_ca(out)


def test_a_template_with_an_unknown_placeholder_is_an_error() -> None:
    assert render_template('a: "${ETPO_PLANT}"', {"ETPO_PLANT": "*"}) == 'a: "*"'
    with pytest.raises(InputError, match=r"x\.json5 uses unknown placeholder\(s\) \$\{ETPO_TYPO\}"):
        render_template('a: "${ETPO_TYPO}"', {"ETPO_PLANT": "*"}, "x.json5")


def test_the_password_dictionary_round_trips_and_rejects_what_it_cannot_hold() -> None:
    assert parse_usrpwd(format_usrpwd({"sensor": "a:b", "observer": "c"})) == {"sensor": "a:b", "observer": "c"}
    for bad in ({"a:b": "x"}, {"sensor": "x\ny"}, {"sensor": ""}):
        with pytest.raises(InputError):
            format_usrpwd(bad)


def test_a_credential_for_every_plant_only_when_asked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 17: ``--plant`` is required, ``'*'`` opens every plant's keys, a named plant only its own."""
    with pytest.raises(SystemExit) as info:
        main(["dev-ca", str(tmp_path / "none")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.count("\n") == 1 and "--plant" in err and not (tmp_path / "none").exists()
    assert main(["dev-ca", "--plant", "*", str(tmp_path / "all")]) == 0
    assert '"etpo/*/y"' in (tmp_path / "all" / "zenoh" / "router-secure.json5").read_text()
    assert main(["dev-ca", "--plant", "tank-1", str(tmp_path / "one")]) == 0
    rendered = (tmp_path / "one" / "zenoh" / "router-secure.json5").read_text()
    assert '"etpo/tank-1/y"' in rendered and '"etpo/*/y"' not in rendered


def test_a_credential_for_several_plants_names_each_and_no_other(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--plant A --plant B``: every key expression of the plant is rendered once per plant, in order (a
    repeated --plant once), in a configuration Zenoh parses; the router's own test is in test_security.py."""
    out = tmp_path / "two"
    assert main(["dev-ca", "--plant", "tank-a", "--plant", "tank-b", "--plant", "tank-a", str(out)]) == 0
    assert "the sensor credential writes tank-a, tank-b" in capsys.readouterr().out
    conf = zenoh.Config.from_file(str(out / "zenoh" / "router-secure.json5"))
    rules = {r["id"]: r["key_exprs"] for r in json.loads(conf.get_json("access_control/rules"))}
    suffixes = ["y", "y/@adv/**", "sensor/**", "sensor/status/@adv/**"]
    assert rules["sensor-writes"] == [f"etpo/{p}/{s}" for s in suffixes for p in ("tank-a", "tank-b")]
    assert rules["observer-writes"] == [
        f"etpo/{p}/{s}" for s in ("estimate", "estimate/@adv/**") for p in ("tank-a", "tank-b")
    ]
    assert rules["read-etpo"] == ["etpo/**", "etpo/**/@adv/**"]  # lines without the plant are not repeated


def test_a_placeholder_with_several_values_repeats_its_lines() -> None:
    text = 'a: "${ETPO_CERTS_DIR}",\nk: [\n  "${ETPO_PLANT}/${ETPO_CERTS_DIR}",\n],\n'
    values = {"ETPO_CERTS_DIR": "d", "ETPO_PLANT": ["p", 'q"']}
    assert render_template(text, values) == 'a: "d",\nk: [\n  "p/d",\n  "q\\"/d",\n],\n'
    assert render_template(text, {**values, "ETPO_PLANT": "p"}) == 'a: "d",\nk: [\n  "p/d",\n],\n'
    with pytest.raises(InputError, match=r"x\.json5: one line repeats for both"):
        render_template('"${ETPO_PLANT}${ETPO_CERTS_DIR}"', {"ETPO_PLANT": ["a"], "ETPO_CERTS_DIR": ["b"]}, "x.json5")
