"""The wheel installs like one package: everything under ``etpo/``, package data included, nothing shadowed.

The wheel is built once (``python -m build --wheel``, as .ci/run does) from a clean copy of the
checkout, so files left in ``build/`` by an earlier build cannot hide a missing one. It is then
installed (``pip install --no-deps --target``) and run from a directory outside the checkout,
with foreign top-level packages named like the repository's folders (``shared``, ...) first on
``PYTHONPATH``: etpo must import only ``etpo.*``. .ci/run goes further and runs ``etpo demo``
from the wheel in a fresh virtual environment.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_TIMEOUT = 300
#: What a clean checkout does not have (and must not feed into the wheel).
_NOT_SOURCE = shutil.ignore_patterns(
    ".git", ".venv", ".ci", "build", "dist", "runs", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis", "*.rrd"
)


def expected_files() -> dict[str, set[str]]:
    """What the wheel must hold: every module of the packages pyproject.toml maps, and the data files.

    The data files are taken from the source tree (``examples/*.toml``, every file of
    ``examples/cascaded_tanks/``, the record with its README of source and licence, ``deploy/zenoh/*.json5``,
    ``deploy/*.json5``), not from pyproject.toml's package-data, so dropping them there is caught. Returns
    ``{"modules": {"etpo/shared/keys.py", ...}, "data": {"etpo/examples/academic.toml", ...}}``.
    """
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    modules = set()
    for package in tool["packages"]:
        folder = REPO / tool["package-dir"].get(package, package.replace(".", "/"))
        modules |= {f"{package.replace('.', '/')}/{p.name}" for p in folder.glob("*.py")}
    data = {f"etpo/examples/{p.name}" for p in (REPO / "examples").glob("*.toml")}
    data |= {f"etpo/examples/cascaded_tanks/{p.name}" for p in (REPO / "examples" / "cascaded_tanks").iterdir()}
    data |= {f"etpo/deploy/zenoh/{p.name}" for p in (REPO / "deploy" / "zenoh").glob("*.json5")}
    data |= {f"etpo/deploy/{p.name}" for p in (REPO / "deploy").glob("*.json5")}
    return {"modules": modules, "data": data}


def wheel_problems(names: list[str], expected: dict[str, set[str]]) -> list[str]:
    """Everything wrong with a wheel's file list: foreign top-level entries, missing or extra modules, missing data."""
    problems = []
    top = {name.split("/", 1)[0] for name in names}
    foreign = sorted(t for t in top if t != "etpo" and not (t.startswith("etpo-") and t.endswith(".dist-info")))
    if foreign:
        problems.append(f"top-level entries other than etpo/: {foreign}")
    modules = {n for n in names if n.endswith(".py")}
    if missing := expected["modules"] - modules:
        problems.append(f"modules missing: {sorted(missing)}")
    if extra := modules - expected["modules"]:
        problems.append(f"modules not in the source tree: {sorted(extra)}")
    if missing := expected["data"] - set(names):
        problems.append(f"package data missing: {sorted(missing)}")
    return problems


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("wheel")
    shutil.copytree(REPO, base / "src", ignore=_NOT_SOURCE)
    proc = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(base / "dist"), str(base / "src")],
        capture_output=True,
        text=True,
        timeout=_TIMEOUT,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    (base / "build.log").write_text(proc.stdout + proc.stderr)
    (built,) = (base / "dist").glob("etpo-*.whl")
    return built


#: What setuptools says when a folder of package data is not a listed package (it would stop shipping it).
_PACKAGE_WARNINGS = re.compile(r"is absent from the `packages` configuration|Package would be ignored")


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel installed into a directory of its own (dependencies come from this environment)."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-compile",
            "--target",
            str(target),
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=_TIMEOUT,
        check=True,
    )
    return target


@pytest.fixture()
def foreign_env(installed: Path, tmp_path: Path) -> dict[str, str]:
    """An environment whose PYTHONPATH has top-level packages named like the repository's folders, then the wheel."""
    foreign = tmp_path / "foreign"
    for name in ("shared", "design_tool", "sensor_service", "observer_service", "examples", "deploy"):
        (foreign / name).mkdir(parents=True)
        (foreign / name / "__init__.py").write_text(f"raise ImportError('the foreign top-level package {name}')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = os.pathsep.join([str(foreign), str(installed)])
    return env


@pytest.mark.slow
def test_the_wheel_holds_etpo_only_with_its_package_data(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        top_level = next(n for n in names if n.endswith(".dist-info/top_level.txt"))
        assert zf.read(top_level).decode().split() == ["etpo"]
    expected = expected_files()
    assert {"etpo/examples/academic.toml", "etpo/examples/three_tank.toml"} <= expected["data"]
    assert {"etpo/deploy/zenoh/router-secure.json5", "etpo/deploy/zenoh/sensor.json5"} <= expected["data"]
    assert "etpo/shared/dev_certs.py" in expected["modules"]
    # The real record ships with the README that keeps its attribution and licence.
    assert {"etpo/examples/cascaded_tanks/estimation.csv", "etpo/examples/cascaded_tanks/README.md"} <= expected["data"]
    assert "CC BY-SA 4.0" in (REPO / "examples" / "cascaded_tanks" / "README.md").read_text()
    assert wheel_problems(names, expected) == []


@pytest.mark.slow
def test_the_build_gives_no_warning_about_unlisted_data_packages(wheel: Path) -> None:
    log = (wheel.parent.parent / "build.log").read_text()
    assert not _PACKAGE_WARNINGS.findall(log), [ln for ln in log.splitlines() if _PACKAGE_WARNINGS.search(ln)]


def test_the_build_warning_pattern_matches_what_setuptools_prints() -> None:
    # Two of setuptools' lines for a data folder missing from `packages` (setuptools 77-80).
    assert _PACKAGE_WARNINGS.search("Package 'etpo.deploy.zenoh' is absent from the `packages` configuration.")
    assert _PACKAGE_WARNINGS.search("!!   ############################ Package would be ignored ####")


def test_the_layout_check_catches_top_level_packages_and_missing_files() -> None:
    expected = {"modules": {"etpo/__init__.py", "etpo/shared/keys.py"}, "data": {"etpo/deploy/zenoh/sensor.json5"}}
    good = ["etpo/__init__.py", "etpo/shared/keys.py", "etpo/deploy/zenoh/sensor.json5", "etpo-0.1.0.dist-info/RECORD"]
    assert wheel_problems(good, expected) == []
    bad = ["shared/__init__.py", "etpo/__init__.py", "etpo/stale.py"]
    problems = wheel_problems(bad, expected)
    assert any("['shared']" in p for p in problems)
    assert any("etpo/shared/keys.py" in p for p in problems)
    assert any("etpo/stale.py" in p for p in problems)
    assert any("sensor.json5" in p for p in problems)


@pytest.mark.slow
def test_design_runs_from_the_wheel_with_a_foreign_shared_package_on_the_path(
    installed: Path, foreign_env: dict[str, str], tmp_path: Path
) -> None:
    # The foreign packages are really there: a top-level import gets them.
    shadowed = subprocess.run(
        [sys.executable, "-c", "import shared"], cwd=tmp_path, env=foreign_env, capture_output=True, text=True
    )
    assert shadowed.returncode != 0 and "the foreign top-level package shared" in shadowed.stderr
    where = subprocess.run(
        [sys.executable, "-c", "import etpo.shared.keys as k; print(k.__file__)"],
        cwd=tmp_path,
        env=foreign_env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert Path(where).is_relative_to(installed), f"etpo was imported from {where}, not from the wheel"

    # `etpo design examples/academic.toml ...` as a user of the wheel runs it, outside the checkout.
    (tmp_path / "examples").mkdir()
    shutil.copy(installed / "etpo" / "examples" / "academic.toml", tmp_path / "examples")
    argv = ["design", "examples/academic.toml", "--alpha", "0.3", "--beta", "1.5", "-o", "academic.design.toml"]
    proc = subprocess.run(
        [str(installed / "bin" / "etpo"), *argv],
        cwd=tmp_path,
        env=foreign_env,
        capture_output=True,
        text=True,
        timeout=_TIMEOUT,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    design = tomllib.loads((tmp_path / "academic.design.toml").read_text())
    assert design["design"]["certificate"]["ok"] is True


@pytest.mark.slow
def test_dev_ca_runs_from_the_wheel_without_the_source_tree(
    installed: Path, foreign_env: dict[str, str], tmp_path: Path
) -> None:
    proc = subprocess.run(
        [str(installed / "bin" / "etpo"), "dev-ca", "--plant", "plant-1", "pki", "IP:192.0.2.10"],
        cwd=tmp_path,
        env=foreign_env,
        capture_output=True,
        text=True,
        timeout=_TIMEOUT,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    shipped = {p.name for p in (installed / "etpo" / "deploy" / "zenoh").glob("*.json5")}
    assert len(shipped) == 7
    assert {p.name for p in (tmp_path / "pki" / "zenoh").glob("*.json5")} == shipped
    assert (tmp_path / "pki" / "router-key.pem").is_file()


def _sh_blocks(markdown: str) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", markdown, re.S)


def test_readme_installs_like_a_user_and_its_test_command_is_the_one_ci_runs() -> None:
    blocks = _sh_blocks((REPO / "README.md").read_text())
    main_job, tests = blocks[0].strip(), blocks[1].strip()
    assert main_job == "python3 -m venv .venv && .venv/bin/pip install . && .venv/bin/etpo demo"
    assert tests == "python3 -m venv .venv && .venv/bin/pip install -e '.[dev]' && .venv/bin/pytest -q"
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    marker = next(i for i, line in enumerate(ci) if line.startswith("# The README's test command"))
    assert ci[marker + 1] == tests.rsplit(".venv/bin/", 1)[1]  # pytest -q
    assert "pip install -q -e '.[dev]'" in ci and "python3 -m venv .ci/venv" in ci
    assert ".ci/wheel" in ci[marker + 2 :]


@pytest.mark.slow
def test_children_import_the_installed_etpo_not_an_etpo_folder_in_the_working_directory(
    installed: Path, tmp_path: Path
) -> None:
    """``etpo demo`` run from a checkout with a non-editable install (the README's main job) must work."""
    (tmp_path / "etpo").mkdir()
    (tmp_path / "etpo" / "__init__.py").write_text("raise ImportError('the etpo folder of the working directory')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(installed)
    spawn = (
        "import subprocess, sys; from etpo.processes import etpo_argv; "
        "sys.exit(subprocess.run(etpo_argv('--version')).returncode)"
    )
    child = subprocess.run(
        [sys.executable, "-P", "-c", spawn], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert child.returncode == 0 and child.stdout.startswith("etpo "), child.stdout + child.stderr
    # The break case: a plain `python -m etpo` from there gets the folder.
    plain = subprocess.run(
        [sys.executable, "-m", "etpo", "--version"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert plain.returncode != 0 and "the etpo folder of the working directory" in plain.stderr
