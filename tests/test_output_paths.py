"""``--summary`` and ``--checkpoint`` are checked for writability before a service starts (issue 17, part 7).

A run that completes and then cannot write its summary has lost it: both services create and remove a
probe file beside the output at start and exit 2 at once with one line. Tests run as root in CI, and
root ignores permission bits, so the read-only places used here are ones root cannot write either: a
read-only tmpfs mount (when this process may mount), ``/sys`` (sysfs refuses new files to anyone) and
a path under a regular file.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_procs import free_port
from sim_helpers import example1

from etpo.cli import main as etpo_main
from etpo.shared.design_file import save_design
from etpo.shared.errors import InputError
from etpo.shared.service_cli import check_output_path

#: A client of a port nobody listens on, tried once: without the probe the run would fail there instead.
_NOWHERE = ("-m", "client", "--connect-retry", "0")


def _cannot_create_in(d: Path) -> bool:
    try:
        (d / ".etpo-test-probe").touch()
    except OSError:
        return True
    (d / ".etpo-test-probe").unlink()
    return False


@pytest.fixture(scope="module")
def ro_mount(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A read-only tmpfs (root cannot write there either); skipped where this process may not mount."""
    d = tmp_path_factory.mktemp("ro")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)


@pytest.fixture
def unwritable(request: pytest.FixtureRequest) -> Path:
    """A directory nobody, root included, can create a file in."""
    d = request.getfixturevalue("ro_mount") if request.param == "ro-tmpfs" else Path("/sys")
    assert d.is_dir() and _cannot_create_in(d), f"{d} is writable here: the test would prove nothing"
    return d


@pytest.mark.parametrize("unwritable", ["ro-tmpfs", "sysfs"], indirect=True)
def test_the_probe_refuses_a_directory_nobody_can_write(unwritable: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"--summary .*: cannot write in .*"):
        check_output_path(str(unwritable / "summary.json"), "--summary")
    ok = check_output_path(str(tmp_path / "summary.json"), "--summary")  # the break case: a writable place
    assert ok == tmp_path / "summary.json" and list(tmp_path.iterdir()) == []  # the probe is gone


@pytest.mark.parametrize("unwritable", ["ro-tmpfs", "sysfs"], indirect=True)
@pytest.mark.parametrize(
    ("role", "flag"), [("observer", "--summary"), ("observer", "--checkpoint"), ("sensor", "--summary")]
)
def test_a_service_with_an_unwritable_output_exits_2_at_once(
    role: str, flag: str, unwritable: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    design = tmp_path / "design.toml"
    save_design(example1(0.3), design)
    target = unwritable / "out.json"
    began = time.monotonic()
    rc = etpo_main([role, str(design), flag, str(target), *_NOWHERE, "-e", f"tcp/127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert f"{flag} '{target}': cannot write in" in err[0] and "Traceback" not in err[0], err
    assert time.monotonic() - began < 5.0  # before any Zenoh session: at once


def test_a_path_under_a_regular_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="does not exist"):
        check_output_path(str(tmp_path / "file" / "summary.json"), "--summary")


def test_the_probe_does_not_touch_an_existing_output(tmp_path: Path) -> None:
    out = tmp_path / "summary.json"
    out.write_text("old")
    with contextlib.suppress(AttributeError):
        os.chmod(out, 0o444)  # read-only: replaced atomically later, so only the directory matters
    assert check_output_path(str(out), "--checkpoint") == out and out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
