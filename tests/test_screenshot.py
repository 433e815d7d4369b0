"""``etpo screenshot``: bad input is one line and exit 2, before any X server or viewer starts.

Rendering itself needs Xvfb and a Vulkan driver (docs/dashboard.md); it runs where Xvfb is installed.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from etpo.cli import main as etpo_main


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    path = tmp_path / "run.rrd"
    path.write_bytes(b"not checked before the viewer opens it")
    return path


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{tmp}/none.rrd", "{tmp}/out.png"], "no recording"),
        (["{rrd}", "{tmp}/no/such/out.png"], "does not exist"),
        (["{rrd}", "{tmp}/out.png", "--size", "big"], "--size 'big': expected WxH"),
        (["{rrd}", "{tmp}/out.png", "--size", "0x10"], "--size '0x10': expected WxH"),
        (["{rrd}", "{tmp}/out.png", "--timeout", "0"], "--timeout 0: must be positive"),
        (["{rrd}"], "the following arguments are required: output"),
    ],
)
def test_bad_screenshot_arguments_are_one_line_and_exit_2(
    args: list[str], message: str, recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.format(tmp=tmp_path, rrd=recording) for a in args]
    try:
        code = etpo_main(["screenshot", *argv])
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "out.png").exists()


def test_without_xvfb_the_error_names_the_packages_to_install(
    recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert etpo_main(["screenshot", str(recording), str(tmp_path / "out.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["etpo screenshot: error: Xvfb is not installed (apt-get install xvfb mesa-vulkan-drivers)"]
