"""Development certificates and secured Zenoh configurations for one machine (``etpo dev-ca``, ``etpo demo --secure``).

:func:`make_dev_ca` writes a development CA, a certificate per role (:mod:`etpo.shared.dev_certs`),
a user/password dictionary with random passwords and the ``deploy/zenoh/*.json5`` templates
rendered with those paths and passwords (:mod:`etpo.shared.zenoh_templates`); everything is
Python (``cryptography``), so it works from an installed wheel. :func:`secure_configs` names the
files of each security level, so the demo, the tests and a real deployment use the very same
configurations:

========  ==========================  =============================================
level     router                      sensor / observer
========  ==========================  =============================================
tls       ``router-tls.json5``        ``sensor.json5`` / ``observer.json5``
mtls      ``router-mtls.json5``       ``sensor.json5`` / ``observer.json5``
secure    ``router-secure.json5``     ``sensor-secure.json5`` / ``observer-secure.json5``
========  ==========================  =============================================

``secure`` is TLS, user/password authentication and an access-control policy (deny by default)
under which only user ``sensor`` may publish a plant's samples, status and liveliness, and only
user ``observer`` its estimates. Each file is a full Zenoh configuration for ``--cfg``; its
endpoints (``tls/0.0.0.0:7447`` for the router, ``tls/router:7447`` for the clients) are meant
to be replaced with ``-l``/``-e`` (e.g. ``tls/127.0.0.1:PORT``; the certificates' SANs hold
``localhost``, ``127.0.0.1`` and ``::1``).
"""

from __future__ import annotations

import datetime as dt
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

from cryptography import x509

from etpo.resources import zenoh_templates
from etpo.shared.dev_certs import ROLES, build_ca, build_leaf, cert_pem, check_ca, key_pem, load_ca, new_key, role_sans
from etpo.shared.errors import InputError
from etpo.shared.keys import validate_plant_id
from etpo.shared.zenoh_templates import USERS, format_usrpwd, new_password, parse_usrpwd, render_template

__all__ = ["LEVELS", "ROLES", "make_dev_ca", "secure_configs"]

LEVELS = ("tls", "mtls", "secure")
Level = Literal["tls", "mtls", "secure"]

_SECRET = 0o600
_PUBLIC = 0o644


def _write(path: Path, data: bytes, mode: int) -> None:
    """Replace ``path`` atomically by ``data`` with exactly ``mode`` (never readable by others in between)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, _SECRET)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            os.fchmod(f.fileno(), mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _read(path: Path) -> bytes | None:
    """``path``'s bytes, or None if it is missing or empty."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    return data or None


def make_dev_ca(
    directory: str | Path,
    *,
    sans: Sequence[str] = (),
    plants: Sequence[str] = ("*",),
    config_certs_dir: str | Path | None = None,
) -> Path:
    """Write the development CA, certificates, passwords and rendered configurations; return ``directory``.

    ``directory`` receives ``ca.pem`` ``ca-key.pem`` (EC P-256, 825 days), ``router.pem``,
    ``sensor.pem``, ``observer.pem`` with their ``*-key.pem`` (CN ``etpo-ROLE``, TLS server and
    client auth), ``usrpwd.txt`` and ``zenoh/*.json5``. Keys, the dictionary and the rendered
    configurations (which hold passwords) are mode 600, certificates 644. Each certificate has
    the SANs ``DNS:localhost``, ``IP:127.0.0.1``, ``IP:::1``, ``DNS:ROLE``, ``DNS:etpo-ROLE`` and ``sans``.
    An existing CA is reused (certificates can be added without handing out a new ``ca.pem``), and
    so are the passwords (and any other users) in ``usrpwd.txt``; the leaves are issued anew.

    Parameters
    ----------
    directory : str or Path
        Output directory (created).
    sans : sequence of str
        Extra subject alternative names (``IP:198.18.0.1``, ``DNS:host``) for every certificate.
    plants : sequence of str
        The plant ids whose keys the access-control policy opens to the sensor and observer
        credentials (and no other), or ``("*",)`` for every plant.
    config_certs_dir : str or Path, optional
        The certificate directory written into the configurations (default: ``directory`` as an
        absolute path), e.g. ``/etc/etpo/certs`` where docker-compose mounts it.

    Returns
    -------
    Path
        ``directory``, absolute.

    Raises
    ------
    InputError
        For a bad SAN or plant id (before anything is written), an unusable existing CA, or a
        directory that cannot be written.
    """
    plants = _plant_list(plants)
    names = {role: role_sans(role, sans) for role in ROLES}
    try:
        templates = sorted(zenoh_templates().glob("*.json5"))
    except FileNotFoundError as exc:
        raise InputError(str(exc)) from None
    out = Path(directory).resolve()
    try:
        return _write_dev_ca(out, names, templates, plants, str(out if config_certs_dir is None else config_certs_dir))
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise InputError(f"cannot write the development CA to {out}: {exc.strerror or exc}{where}") from None


def _plant_list(plants: Sequence[str]) -> list[str]:
    """The distinct plant ids of a credential, in order; ``*`` (every plant) only alone.

    Raises
    ------
    InputError
        For an invalid plant id, none at all, or ``*`` beside named plants.
    """
    listed = [plants] if isinstance(plants, str) else list(plants)
    if not listed:
        raise InputError("name the plants of the credential (--plant ID, repeated; --plant '*' for every plant)")
    if "*" in listed and len(set(listed)) > 1:
        raise InputError("--plant '*' (every plant) stands alone: drop it, or the plants named beside it")
    for plant in listed:
        if plant != "*":
            try:
                validate_plant_id(plant)
            except InputError as exc:
                raise InputError(f"{exc}, or * for every plant") from None
    return list(dict.fromkeys(listed))


def _write_dev_ca(
    out: Path, names: dict[str, list[x509.GeneralName]], templates: list[Path], plants: list[str], certs_dir: str
) -> Path:
    """The writing half of :func:`make_dev_ca`, on validated arguments (``names``: each role's SANs)."""
    (out / "zenoh").mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    ca_data, ca_key_data = _read(out / "ca.pem"), _read(out / "ca-key.pem")
    if ca_data and ca_key_data:
        ca_cert, ca_key = load_ca(ca_data, ca_key_data, str(out))
        check_ca(ca_cert, ca_key, now, str(out))
    elif ca_data or ca_key_data:
        present, absent = ("ca.pem", "ca-key.pem") if ca_data else ("ca-key.pem", "ca.pem")
        raise InputError(
            f"{out} has {present} but no {absent}: restore it, or remove {present} to make a new CA "
            "(a host that only checks certificates needs ca.pem, never this command)"
        )
    else:
        ca_key = new_key()
        ca_cert = build_ca(ca_key, now)
        _write(out / "ca-key.pem", key_pem(ca_key), _SECRET)
        _write(out / "ca.pem", cert_pem(ca_cert), _PUBLIC)
    for role, role_names in names.items():
        key = new_key()
        _write(out / f"{role}-key.pem", key_pem(key), _SECRET)
        _write(out / f"{role}.pem", cert_pem(build_leaf(role, key, ca_cert, ca_key, role_names, now)), _PUBLIC)

    passwords = parse_usrpwd((_read(out / "usrpwd.txt") or b"").decode("utf-8", errors="replace"))
    for user in USERS:
        passwords.setdefault(user, new_password())
    _write(out / "usrpwd.txt", format_usrpwd(passwords).encode(), _SECRET)

    values = {
        "ETPO_CERTS_DIR": certs_dir,
        "ETPO_PLANT": plants,
        "ETPO_SENSOR_PASSWORD": passwords["sensor"],
        "ETPO_OBSERVER_PASSWORD": passwords["observer"],
    }
    for template in templates:
        text = render_template(template.read_text(encoding="utf-8"), values, template.name)
        _write(out / "zenoh" / template.name, text.encode("utf-8"), _SECRET)
    return out


def secure_configs(
    directory: str | Path,
    *,
    level: Level = "secure",
    plants: Sequence[str] = ("*",),
    sans: Sequence[str] = (),
) -> dict[str, Path]:
    """Make certificates and configurations in ``directory``; return each role's ``--cfg`` file.

    Parameters
    ----------
    directory : str or Path
        Where the CA, certificates, passwords and rendered ``zenoh/*.json5`` go (e.g. a
        temporary directory the caller removes).
    level : {"tls", "mtls", "secure"}
        Security level (see the module docstring); ``secure`` by default.
    plants, sans
        As in :func:`make_dev_ca`.

    Returns
    -------
    dict of str to Path
        ``{"router": ..., "sensor": ..., "observer": ...}``, existing JSON5 files.

    Raises
    ------
    InputError
        For an unknown level, or as :func:`make_dev_ca`.
    """
    if level not in LEVELS:
        raise InputError(f"unknown security level {level!r}: choose one of {', '.join(LEVELS)}")
    zenoh_dir = make_dev_ca(directory, sans=sans, plants=plants) / "zenoh"
    client_suffix = "-secure" if level == "secure" else ""
    files = {
        "router": zenoh_dir / f"router-{level}.json5",
        "sensor": zenoh_dir / f"sensor{client_suffix}.json5",
        "observer": zenoh_dir / f"observer{client_suffix}.json5",
    }
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise InputError(f"the development CA did not write {', '.join(missing)} (no such template shipped)")
    return files
