"""Outputs every command shares: ``--version`` on each subcommand, and ``etpo sweep --plot``."""

from __future__ import annotations

from pathlib import Path

import pytest

from etpo import __version__
from etpo.bench import _RUNNERS
from etpo.cli import COMMANDS, main
from etpo.resources import example_plant

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_prints_the_version(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"etpo {__version__}\n"


@pytest.mark.parametrize("bench", sorted(_RUNNERS))
def test_every_bench_subcommand_prints_the_version(bench: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", bench, "--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"etpo {__version__}\n"


def test_the_top_level_version_is_the_same(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"etpo {__version__}\n"


def test_sweep_writes_a_png_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep.png"
    rc = main(["sweep", str(example_plant("academic.toml")), "--alpha", "0.3,0.9", "--beta", "1.5", "--plot", str(out)])
    assert rc == 0
    assert out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 10_000
    assert f"plot written to {out}" in capsys.readouterr().err


def test_sweep_refuses_a_plot_file_it_cannot_write_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = str(example_plant("academic.toml"))
    assert main(["sweep", plant, "--alpha", "0.3", "--beta", "1.5", "--plot", str(tmp_path / "s.txt")]) == 2
    assert main(["sweep", plant, "--alpha", "0.3", "--beta", "1.5", "--plot", str(tmp_path / "no" / "s.png")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("etpo sweep: error: plot file") for line in err)
    assert "designing" not in "".join(err)  # refused before the first solve


def _help(command: str, capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit):
        main([command, "--help"])
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


def test_the_rerun_help_states_each_commands_own_default(capsys: pytest.CaptureFixture[str]) -> None:
    demo = _help("demo", capsys)
    assert "(default: save runs/<run-id>.rrd)" in demo and "off (default)" not in demo
    assert "(default: off)" in _help("sensor", capsys)
