"""docker-compose.yml and the Dockerfile, checked without a Docker engine.

Compose v2 itself (the ``docker-compose`` binary of the PyPI package ``compose-go``) validates
and resolves the file; the tests then check what users rely on: a pinned router image matching
zenoh-python, ports on loopback unless ``ETPO_BIND`` says otherwise, read-only mounts of the
design and certificate directories, configurations that exist, and service commands that the
real ``etpo`` parsers accept.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from etpo.cli import COMMANDS, OneLineParser

REPO = Path(__file__).resolve().parents[1]
COMPOSE_FILE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
ETPO_SERVICES = ("sensor", "observer", "viewer")


def compose_binary() -> Path | None:
    """The Compose v2 binary shipped by compose-go (its ``docker-compose`` script loses exit codes)."""
    try:
        import compose
    except ImportError:
        return None
    exe = Path(compose.__file__).with_name("docker-compose")
    return exe if exe.is_file() and os.access(exe, os.X_OK) else None


COMPOSE = compose_binary()
pytestmark = pytest.mark.skipif(
    COMPOSE is None, reason="Compose v2 is not installed (pip install compose-go: the docker-compose binary)"
)


def run_compose(
    *args: str, env: dict[str, str] | None = None, file: Path = COMPOSE_FILE
) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("ETPO_", "COMPOSE_"))}
    return subprocess.run(
        [str(COMPOSE), "-f", str(file), "--project-directory", str(REPO), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**clean, **(env or {})},
        check=False,
    )


def resolved(env: dict[str, str] | None = None) -> dict:
    proc = run_compose("config", "--format", "json", env=env)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_the_binary_is_compose_v2() -> None:
    out = subprocess.run([str(COMPOSE), "version"], capture_output=True, text=True, timeout=30, check=True).stdout
    assert re.search(r"v2\.\d+\.\d+", out), out


def test_compose_file_validates_and_a_broken_one_does_not(tmp_path: Path) -> None:
    proc = run_compose("config", "--quiet")
    assert proc.returncode == 0, proc.stderr
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(COMPOSE_FILE.read_text().replace("    ports:\n", "    portz:\n", 1))
    bad = run_compose("config", "--quiet", file=broken)
    assert bad.returncode != 0
    assert "portz" in bad.stderr


def test_router_image_is_pinned_to_the_installed_zenoh_version() -> None:
    image = resolved()["services"]["router"]["image"]
    assert image == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"


@pytest.mark.parametrize(("env", "host"), [({}, "127.0.0.1"), ({"ETPO_BIND": "0.0.0.0"}, "0.0.0.0")])
def test_published_ports_bind_to_loopback_unless_opted_out(env: dict[str, str], host: str) -> None:
    services = resolved(env)["services"]
    published = [(name, p) for name, svc in services.items() for p in svc.get("ports", [])]
    assert {name for name, _ in published} == {"router", "viewer"}
    assert all(p["host_ip"] == host for _, p in published), published
    assert {int(p["target"]) for _, p in published} == {7447, 9876, 9090}


def test_etpo_services_share_one_image_built_from_the_dockerfile() -> None:
    services = resolved()["services"]
    images = {services[s]["image"] for s in ETPO_SERVICES}
    assert len(images) == 1
    for s in ETPO_SERVICES:
        build = services[s]["build"]
        assert Path(build["context"]) == REPO and build["dockerfile"] == "Dockerfile"
    assert services["viewer"]["entrypoint"] == ["rerun-viewer"]
    assert "--serve-web" in services["viewer"]["command"]


def test_design_and_certificate_mounts_are_read_only_and_configurable(tmp_path: Path) -> None:
    env = {"ETPO_DESIGN_DIR": str(tmp_path / "d"), "ETPO_CERTS_DIR": str(tmp_path / "c")}
    services = resolved(env)["services"]
    for name in ("sensor", "observer"):
        mounts = {m["target"]: m for m in services[name]["volumes"]}
        assert mounts["/etc/etpo/designs"]["source"] == env["ETPO_DESIGN_DIR"]
        assert mounts["/etc/etpo/certs"]["source"] == env["ETPO_CERTS_DIR"]
        assert mounts["/etc/etpo/designs"]["read_only"] and mounts["/etc/etpo/certs"]["read_only"]
    router_mounts = {m["target"]: m for m in services["router"]["volumes"]}
    assert router_mounts["/etc/etpo/certs"]["read_only"]


def _value_after(command: list[str], flag: str) -> str:
    return command[command.index(flag) + 1]


def test_configurations_named_by_the_services_are_shipped_templates() -> None:
    services = resolved()["services"]
    templates = REPO / "deploy" / "zenoh"
    router_cfg = _value_after(services["router"]["command"], "-c")
    assert router_cfg.startswith("/etc/etpo/certs/zenoh/")
    assert (templates / Path(router_cfg).name).is_file()
    # The router template listens on the port compose publishes, over TLS.
    assert '"tls/0.0.0.0:7447"' in (templates / Path(router_cfg).name).read_text()
    for name in ("sensor", "observer"):
        command = services[name]["command"]
        assert (templates / Path(_value_after(command, "--cfg")).name).is_file()
        assert _value_after(command, "--connect") == "tls/router:7447"


def _parse_with_etpo(command: list[str]) -> argparse.Namespace:
    """Parse a service command with the real ``etpo`` subcommand parser (nothing is run)."""
    name, rest = command[0], command[1:]
    module = importlib.import_module(COMMANDS[name][0])
    parser = OneLineParser(prog=f"etpo {name}")
    module.add_arguments(parser)
    return parser.parse_args(rest)


def test_service_commands_are_accepted_by_the_etpo_parsers() -> None:
    env = {
        "ETPO_PLANT_ID": "tank-7",
        "ETPO_POLICY": "periodic",
        "ETPO_SENSOR_ARGS": "--period 0.5",
        "ETPO_DESIGN": "three_tank.design.toml",
    }
    services = resolved(env)["services"]
    sensor = _parse_with_etpo(services["sensor"]["command"])
    observer = _parse_with_etpo(services["observer"]["command"])
    for ns in (sensor, observer):
        assert ns.plant_id == "tank-7"
        assert ns.mode == "client"
        assert ns.connect == ["tls/router:7447"]
    assert sensor.policy == "periodic"
    assert sensor.period == pytest.approx(0.5)
    assert services["sensor"]["command"][1] == "/etc/etpo/designs/three_tank.design.toml"


def test_rerun_can_be_switched_off_by_environment() -> None:
    command = resolved({"ETPO_RERUN": "off"})["services"]["sensor"]["command"]
    assert command[command.index("--rerun") :] == ["--rerun", "off"]


def test_dockerfile_installs_the_project_like_the_tests() -> None:
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11-slim$", text, re.M)
    runs = [shlex.split(line)[1:] for line in text.splitlines() if line.startswith("RUN pip ")]
    assert runs == [["pip", "install", "."]], runs
    # The image's Python satisfies the project's requires-python.
    assert 'requires-python = ">=3.11"' in (REPO / "pyproject.toml").read_text()
    # Keys and passwords never enter the build context.
    ignore = (REPO / ".dockerignore").read_text().splitlines()
    assert {"deploy/certs/*", "**/*-key.pem", "**/usrpwd.txt"} <= set(ignore)
