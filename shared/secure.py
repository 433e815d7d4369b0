"""Development certificates and secured Zenoh configurations for one machine (``etpo demo --secure``).

Everything is made by ``deploy/certs/make-dev-ca.sh`` (openssl): a development CA, a certificate
per role, a user/password dictionary with random passwords, and the ``deploy/zenoh/*.json5``
templates rendered with those paths and passwords. This module only runs that script and names
the files of each security level, so the demo, the tests and a real deployment use the very
same configurations:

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

import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

from etpo.shared.errors import InputError

__all__ = [
    "DEV_CA_SCRIPT_ENV",
    "LEVELS",
    "ROLES",
    "dev_ca_script",
    "make_dev_ca",
    "secure_configs",
]

#: Environment variable naming ``make-dev-ca.sh`` when etpo is installed without its source tree.
DEV_CA_SCRIPT_ENV = "ETPO_DEV_CA_SCRIPT"
ROLES = ("router", "sensor", "observer")
LEVELS = ("tls", "mtls", "secure")
Level = Literal["tls", "mtls", "secure"]

_SCRIPT_TIMEOUT_S = 60.0


def dev_ca_script() -> Path:
    """The path of ``make-dev-ca.sh``: ``$ETPO_DEV_CA_SCRIPT``, else ``deploy/certs/`` of the source tree.

    Raises
    ------
    InputError
        If the script is not found (etpo installed from a wheel without the variable set).
    """
    named = os.environ.get(DEV_CA_SCRIPT_ENV)
    script = Path(named) if named else Path(__file__).resolve().parents[1] / "deploy" / "certs" / "make-dev-ca.sh"
    if not script.is_file():
        where = f"${DEV_CA_SCRIPT_ENV}={named}" if named else str(script)
        raise InputError(
            f"the development CA script is missing ({where}): run from an etpo source tree or set "
            f"{DEV_CA_SCRIPT_ENV} to deploy/certs/make-dev-ca.sh"
        )
    return script


def make_dev_ca(
    directory: str | Path,
    *,
    sans: Sequence[str] = (),
    plant: str = "*",
    config_certs_dir: str | Path | None = None,
) -> Path:
    """Run ``make-dev-ca.sh`` into ``directory`` and return it as an absolute path.

    Parameters
    ----------
    directory : str or Path
        Output directory (created). An existing CA there is reused.
    sans : sequence of str
        Extra subject alternative names (``IP:198.18.0.1``, ``DNS:host``) for every certificate.
    plant : str
        The plant id whose keys the access-control policy opens to the sensor and observer,
        or ``"*"`` for every plant.
    config_certs_dir : str or Path, optional
        The certificate directory written into the configurations (default: ``directory``).

    Raises
    ------
    InputError
        If openssl or the script is missing, or the script fails (its last line is reported).
    """
    if shutil.which("openssl") is None:
        raise InputError("openssl is not installed: it is needed to make the development certificates")
    script = dev_ca_script()
    out = Path(directory).resolve()
    cmd = ["sh", str(script)]
    if config_certs_dir is not None:
        cmd += ["--config-certs-dir", str(config_certs_dir)]
    cmd += ["--plant", plant, str(out), *sans]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=_SCRIPT_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        raise InputError(f"{script.name} did not finish within {_SCRIPT_TIMEOUT_S:.0f} s") from None
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines()
        raise InputError(f"{script.name} failed: {lines[-1] if lines else f'exit code {proc.returncode}'}")
    return out


def secure_configs(
    directory: str | Path,
    *,
    level: Level = "secure",
    plant: str = "*",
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
    plant, sans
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
    zenoh_dir = make_dev_ca(directory, sans=sans, plant=plant) / "zenoh"
    client_suffix = "-secure" if level == "secure" else ""
    files = {
        "router": zenoh_dir / f"router-{level}.json5",
        "sensor": zenoh_dir / f"sensor{client_suffix}.json5",
        "observer": zenoh_dir / f"observer{client_suffix}.json5",
    }
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise InputError(f"the development CA script did not write {', '.join(missing)}")
    return files
