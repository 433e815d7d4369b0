"""Rules of the one installed namespace: BLAS threads pinned in one place, no ``sys.path`` edits.

OpenBLAS reads ``OPENBLAS_NUM_THREADS`` once, when numpy loads it: importing ``etpo`` first gives
one BLAS thread (read back from OpenBLAS itself), numpy first gives the machine's default, which
is what the pin is for. A user's explicit value is kept.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import etpo

REPO = Path(__file__).resolve().parents[1]
_THREADS = """
import ctypes, glob, os, sys
if sys.argv[1] == "etpo-first":
    import etpo.shared.model
import numpy as np
libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*.so"))
if not libs:
    print("no-openblas"); raise SystemExit(0)
lib = ctypes.CDLL(libs[0])
get = getattr(lib, "scipy_openblas_get_num_threads64_", None) or getattr(lib, "openblas_get_num_threads", None)
print(get() if get else "no-openblas", os.environ.get("OPENBLAS_NUM_THREADS", "unset"))
"""


def _threads(order: str, **env: str) -> list[str]:
    clean = {k: v for k, v in os.environ.items() if k not in etpo.BLAS_THREAD_VARIABLES}
    out = subprocess.run(
        [sys.executable, "-c", _THREADS, order], env=clean | env, capture_output=True, text=True, timeout=60, check=True
    ).stdout.split()
    if out[0] == "no-openblas":
        pytest.skip("numpy here is not linked with scipy-openblas: the thread count cannot be read back")
    return out


def test_importing_etpo_before_numpy_gives_openblas_one_thread() -> None:
    assert _threads("etpo-first") == ["1", "1"]


def test_numpy_first_keeps_the_default_thread_count_that_the_pin_avoids() -> None:
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the default is one thread as well")
    threads, variable = _threads("numpy-first")
    assert variable == "unset" and int(threads) > 1


def test_an_explicit_thread_count_is_kept() -> None:
    assert _threads("etpo-first", OPENBLAS_NUM_THREADS="2") == ["2", "2"]


def test_the_tests_run_with_the_pin_even_where_a_test_module_loads_numpy_first() -> None:
    """conftest.py imports etpo before any test module (tests/_blas_probe.py imports numpy first)."""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the default is one thread as well")
    _threads("etpo-first")  # skips where OpenBLAS cannot be read back
    clean = {k: v for k, v in os.environ.items() if k not in etpo.BLAS_THREAD_VARIABLES}
    probe = Path(__file__).with_name("_blas_probe.py")
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(probe)],
        env=clean, capture_output=True, text=True, timeout=120, check=False, cwd=REPO,
    )  # fmt: skip
    assert res.returncode == 0 and "1 passed" in res.stdout, res.stdout[-2000:]


def test_the_pin_is_written_in_one_place_and_nothing_edits_sys_path() -> None:
    pin = re.compile(r"""environ\.setdefault\(|environ\[[^]]*NUM_THREADS[^]]*\]\s*=|_NUM_THREADS["']\s*:""")
    path_edit = re.compile(r"sys\.path\.(insert|append|extend)\(|sys\.path\s*\+?=")
    pins, edits = [], []
    for f in sorted(REPO.rglob("*.py")):
        rel = f.relative_to(REPO)
        if rel.parts[0].startswith(".") or rel.parts[0] in {"runs", "build"} or f == Path(__file__):
            continue
        text = f.read_text()
        pins += [str(rel)] if pin.search(text) else []
        edits += [str(rel)] if path_edit.search(text) else []
    assert pins == ["etpo/__init__.py"]
    # benchmarks/wire_codec.py moves with the codec rewrite (helper core); nothing else may edit the path.
    assert set(edits) <= {"benchmarks/wire_codec.py"}, edits


# The old top-level names, as code would write them: ``from shared.x``, ``import design_tool``,
# ``python -m sensor_service``. ``etpo.shared.x`` does not match (the name must not follow a dot).
_OLD_PACKAGES = r"(?:shared|design_tool|sensor_service|observer_service|examples|deploy)"
_OLD_NAMESPACE = re.compile(
    rf"(?<![.\w])(?:from {_OLD_PACKAGES}[.\s]|import {_OLD_PACKAGES}\b|python -m {_OLD_PACKAGES}\b)"
)


# observer_service/ belongs to another change in flight (its two docstrings are fixed there).
def _old_namespace_uses(text: str) -> list[str]:
    return [m.group(0).strip() for m in _OLD_NAMESPACE.finditer(text)]


def test_the_old_namespace_rule_flags_old_imports_and_module_runs_but_not_etpo_ones() -> None:
    assert _old_namespace_uses("from shared.telemetry import x\npython -m design_tool a.toml\nimport examples") == [
        "from shared.",
        "python -m design_tool",
        "import examples",
    ]
    etpo_text = "from etpo.shared.telemetry import x\npython -m etpo.design_tool\nthe shared state"
    assert _old_namespace_uses(etpo_text) == []


def test_docs_docstrings_and_code_use_the_etpo_namespace_only() -> None:
    found = []
    for f in sorted([*REPO.rglob("*.py"), *REPO.rglob("*.md"), REPO / "Dockerfile", REPO / "docker-compose.yml"]):
        rel = f.relative_to(REPO)
        if rel.parts[0].startswith(".") or rel.parts[0] in {"runs", "build"} or f == Path(__file__):
            continue
        found += [f"{rel}: {use}" for use in _old_namespace_uses(f.read_text())]
    # test_packaging checks that a foreign top-level `shared` package is not the one imported.
    assert found == ["tests/test_packaging.py: import shared"], found
