"""Files shipped inside the package, found through :mod:`importlib.resources`.

The example plant files and records (``examples/``, installed as ``etpo.examples``; a record
is a folder with its data and a README of source and licence) and the Zenoh deploy templates
(``deploy/zenoh/``, installed as ``etpo.deploy``) are package data, so an installed wheel finds
them exactly as a source checkout does.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["example_plant", "example_plants", "example_record", "example_records", "zenoh_templates"]


def _on_disk(resource: object, what: str) -> Path:
    path = Path(str(resource))
    if not path.exists():
        raise FileNotFoundError(f"etpo is installed without its {what} ({path}): reinstall the package")
    return path


def example_plant(name: str) -> Path:
    """The path of the example plant file ``name`` (``"academic.toml"``, ``"three_tank.toml"``)."""
    return _on_disk(files("etpo.examples").joinpath(name), f"example plant file {name!r}")


def example_plants() -> list[str]:
    """The names of the shipped example plant files."""
    return sorted(p.name for p in files("etpo.examples").iterdir() if p.name.endswith(".toml"))


def example_records() -> list[str]:
    """The names of the shipped records: folders of ``etpo.examples`` with a ``README.md``."""
    return sorted(p.name for p in files("etpo.examples").iterdir() if p.is_dir() and p.joinpath("README.md").is_file())


def example_record(name: str) -> Path:
    """The folder of the shipped record ``name`` (``"cascaded_tanks"``): its data files and README."""
    return _on_disk(files("etpo.examples").joinpath(name), f"example record {name!r}")


def deploy_config(name: str) -> Path:
    """A shipped Zenoh configuration that is not a TLS template (``lowlatency.json5``): ``--cfg`` takes it as is."""
    return _on_disk(files("etpo.deploy").joinpath(name), f"Zenoh configuration {name!r}")


def zenoh_templates() -> Path:
    """The directory of the Zenoh JSON5 templates (``router-tls.json5``, ``sensor-secure.json5``, ...)."""
    return _on_disk(files("etpo.deploy").joinpath("zenoh"), "Zenoh deploy templates")
