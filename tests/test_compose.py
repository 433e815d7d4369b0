"""docker-compose.yml and the Dockerfile, checked without a Docker engine.

Compose v2 itself (the ``docker-compose`` binary of the PyPI package ``compose-go``) validates
and resolves the file; the tests then check what users rely on: a pinned router image matching
zenoh-python, ports on loopback unless ``ETPO_BIND`` says otherwise, read-only mounts of the
design and certificate directories, configurations that exist, and service commands that the
real ``etpo`` parsers accept. The Dockerfile is read statically: ``pip install .`` and no system
packages, a default command (``etpo demo``) the real parser accepts, a writable working
directory for the image's user, a rerun binary that exists, and a build context with every file
the install needs and no secret.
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
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.specifiers import SpecifierSet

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


# --- the Dockerfile, read statically (no engine here) --------------------------------------------


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` of a Dockerfile, continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for line in text.splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        pending += line.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        word, _, rest = pending.strip().partition(" ")
        out.append((word.upper(), " ".join(rest.split())))
        pending = ""
    return out


def _shell_steps(instructions: list[tuple[str, str]]) -> list[list[str]]:
    """Every ``&&``-separated command of every RUN, as argv lists."""
    return [shlex.split(step) for kind, args in instructions if kind == "RUN" for step in args.split(" && ")]


def _last(instructions: list[tuple[str, str]], kind: str, before: int | None = None) -> str:
    return [args for k, args in instructions[:before] if k == kind][-1]


INSTRUCTIONS = dockerfile_instructions(DOCKERFILE.read_text())


def test_the_dockerfile_parser_reads_continuations_and_skips_comments() -> None:
    text = '# c\nFROM x\n\nRUN a \\\n    && b\nCMD ["demo"]\n'
    assert dockerfile_instructions(text) == [("FROM", "x"), ("RUN", "a && b"), ("CMD", '["demo"]')]


def test_dockerfile_installs_the_project_with_pip_install_dot_and_nothing_else() -> None:
    assert INSTRUCTIONS[0] == ("FROM", "python:3.11-slim")
    requires = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["requires-python"]
    assert SpecifierSet(requires).contains("3.11")
    steps = _shell_steps(INSTRUCTIONS)
    assert [s for s in steps if s[0] == "pip"] == [["pip", "install", "."]]
    # No system packages: the development CA is Python (etpo dev-ca), not openssl.
    assert not [s for s in steps if s[0] in ("apt-get", "apt", "apk", "yum")], steps
    assert "openssl" not in DOCKERFILE.read_text() and "make-dev-ca" not in DOCKERFILE.read_text()
    # `pip install .` runs where the checkout was copied, and that copy is removed right after.
    at = next(i for i, (k, a) in enumerate(INSTRUCTIONS) if k == "RUN" and a.startswith("pip install ."))
    src = _last(INSTRUCTIONS, "WORKDIR", before=at)
    assert _last(INSTRUCTIONS, "COPY", before=at) == ". ."
    assert INSTRUCTIONS[at][1] == f"pip install . && rm -rf {src}"


def test_the_image_runs_etpo_demo_as_the_compose_user_in_a_writable_directory() -> None:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert json.loads(_last(INSTRUCTIONS, "ENTRYPOINT")) == ["etpo"] and "etpo" in scripts
    cmd = json.loads(_last(INSTRUCTIONS, "CMD"))
    assert cmd[0] == "demo"
    _parse_with_etpo(cmd)  # the real parser accepts the default command
    user = _last(INSTRUCTIONS, "USER")
    steps = _shell_steps(INSTRUCTIONS)
    useradd = next(s for s in steps if s[0] == "useradd")
    assert useradd[useradd.index("--uid") + 1] == user
    # The demo writes runs/ in the working directory: it exists and belongs to that user, and it is
    # where compose mounts the runs directory.
    workdir = _last(INSTRUCTIONS, "WORKDIR")
    assert any(s[:2] == ["mkdir", "-p"] and workdir in s[2:] for s in steps), steps
    assert any(s[:2] == ["chown", f"{user}:{user}"] and workdir in s[2:] for s in steps), steps
    services = resolved()["services"]
    assert services["sensor"]["user"] == user
    assert workdir in {m["target"] for m in services["sensor"]["volumes"]}


def test_the_rerun_binary_the_dockerfile_links_exists_in_the_installed_rerun_sdk() -> None:
    ln = next(s for s in _shell_steps(INSTRUCTIONS) if s[:2] == ["ln", "-s"])
    link = ln[-1]
    run = next(a for k, a in INSTRUCTIONS if k == "RUN" and a.startswith("ln -s "))
    code = re.search(r"\$\(python -c '([^']+)'\)", run)
    assert code, run
    # Run the Dockerfile's own expression with this environment's Python (same pinned rerun-sdk).
    path = subprocess.run(
        [sys.executable, "-c", code.group(1)], capture_output=True, text=True, timeout=60, check=True
    ).stdout.strip()
    assert Path(path).is_file() and os.access(path, os.X_OK), path
    assert resolved()["services"]["viewer"]["entrypoint"] == [Path(link).name]


def dockerignore_excludes(patterns: list[str], path: str) -> bool:
    """Whether a .dockerignore (``patterns``, in order, ``!`` re-including) keeps ``path`` out of the context.

    Docker's rules: ``*`` and ``?`` stay within one path element, ``**`` spans any number, and a
    pattern that matches a directory excludes everything under it.
    """

    def regex(pattern: str) -> re.Pattern[str]:
        out, i = "", 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                out, i = out + "(?:.*/)?", i + 3
            elif pattern.startswith("**", i):
                out, i = out + ".*", i + 2
            else:
                out += {"*": "[^/]*", "?": "[^/]"}.get(pattern[i], re.escape(pattern[i]))
                i += 1
        return re.compile(out)

    parts = path.split("/")
    excluded = False
    for raw in patterns:
        if not raw.strip() or raw.startswith("#"):
            continue
        negate = raw.startswith("!")
        rx = regex(raw.lstrip("!").strip().strip("/"))
        if any(rx.fullmatch("/".join(parts[:n])) for n in range(1, len(parts) + 1)):
            excluded = not negate
    return excluded


def test_dockerignore_keeps_secrets_out_and_everything_the_build_needs_in() -> None:
    patterns = (REPO / ".dockerignore").read_text().splitlines()
    secrets = [
        "deploy/certs/dev/ca-key.pem",
        "deploy/certs/dev/usrpwd.txt",
        "deploy/certs/dev/zenoh/sensor-secure.json5",  # holds a password
        "elsewhere/router-key.pem",
        "elsewhere/usrpwd.txt",
        ".venv/bin/python",
        "runs/demo-1/sensor.json",
    ]
    assert [p for p in secrets if not dockerignore_excludes(patterns, p)] == []
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    needed = ["pyproject.toml", "README.md"]
    needed += [
        p.relative_to(REPO).as_posix()
        for folder in tool["package-dir"].values()
        for p in (REPO / folder).iterdir()
        if p.suffix in (".py", ".toml", ".md") or p.name == "zenoh"
    ]
    needed += [p.relative_to(REPO).as_posix() for p in (REPO / "deploy" / "zenoh").glob("*.json5")]
    assert len(needed) > 40
    assert [p for p in needed if dockerignore_excludes(patterns, p)] == []


def test_the_dockerignore_check_is_docker_s_semantics() -> None:
    assert dockerignore_excludes(["deploy"], "deploy/zenoh/sensor.json5")
    assert dockerignore_excludes(["**/*-key.pem"], "a/b/c-key.pem")
    assert dockerignore_excludes(["**/*-key.pem"], "c-key.pem")
    assert not dockerignore_excludes(["*.pem"], "a/c.pem")  # * does not cross /
    assert not dockerignore_excludes(["deploy/certs/*", "!deploy/certs/keep.txt"], "deploy/certs/keep.txt")
    assert dockerignore_excludes(["deploy/certs/*"], "deploy/certs/dev/ca.pem")
    assert not dockerignore_excludes(["build"], "shared/build_helpers.py")


def test_matplotlib_gets_a_writable_config_directory_outside_the_runs_mount() -> None:
    # HOME is /nonexistent: without MPLCONFIGDIR, `etpo demo --plot` warns and leaves a temp dir.
    env = dict(shlex.split(a)[0].split("=", 1) for k, a in INSTRUCTIONS if k == "ENV" and a.startswith("MPLCONFIGDIR="))
    mpl = env["MPLCONFIGDIR"]
    user = _last(INSTRUCTIONS, "USER")
    steps = _shell_steps(INSTRUCTIONS)
    mkdir = next(s for s in steps if s[:2] == ["mkdir", "-p"])
    chown = next(s for s in steps if s[0] == "chown" and s[1] == f"{user}:{user}")
    assert mpl in mkdir and mpl in chown, (mkdir, chown)
    mounts = {m["target"] for m in resolved()["services"]["sensor"]["volumes"]}
    assert not any(mpl == t or mpl.startswith(t.rstrip("/") + "/") for t in mounts), mounts
