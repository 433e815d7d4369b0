"""``etpo examples``: the shipped plant files and records are listed, copied, and never overwritten."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from etpo.cli import main
from etpo.design_tool.cli_design import add_arguments as design_arguments
from etpo.example_files import copy_examples, shipped_examples
from etpo.resources import example_plant
from etpo.shared.errors import InputError
from etpo.shared.plant_file import load_plant_file

SOURCE = Path(__file__).resolve().parents[1] / "examples"


def test_the_list_names_every_plant_file_and_record_of_the_source_tree(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["examples"]) == 0
    out = capsys.readouterr().out
    names = [line.split()[0] for line in out.splitlines()[:-1]]
    expected = [*sorted(p.name for p in SOURCE.glob("*.toml")), "cascaded_tanks/"]
    assert names == expected
    assert "The paper's Example 1: an academic second-order positive system." in out
    assert "-o DIR" in out.splitlines()[-1]


def test_copying_one_plant_gives_a_file_the_design_tools_load(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["examples", "academic", "-o", str(tmp_path / "mine")]) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / "mine" / "academic.toml")]
    copied = tmp_path / "mine" / "academic.toml"
    assert copied.read_bytes() == example_plant("academic.toml").read_bytes()
    assert load_plant_file(copied, warn=False).system.name == "academic"
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["academic.toml"]


def test_a_record_is_copied_with_its_readme_of_source_and_licence(tmp_path: Path) -> None:
    assert main(["examples", "cascaded_tanks/", "-o", str(tmp_path)]) == 0
    folder = tmp_path / "cascaded_tanks"
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "estimation.csv"]
    assert "CC BY-SA 4.0" in (folder / "README.md").read_text()
    assert (folder / "estimation.csv").read_bytes() == (SOURCE / "cascaded_tanks" / "estimation.csv").read_bytes()


def test_nothing_is_overwritten_and_nothing_is_copied_when_one_target_exists(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "three_tank.toml").write_text("mine\n")
    assert main(["examples", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "three_tank.toml exists; not overwriting" in err
    assert (tmp_path / "three_tank.toml").read_text() == "mine\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["three_tank.toml"]  # academic.toml not copied either


def test_the_copy_refuses_a_dangling_symlink_too(tmp_path: Path) -> None:
    (tmp_path / "academic.toml").symlink_to(tmp_path / "nowhere")
    academic = [ex for ex in shipped_examples() if ex.name == "academic.toml"]
    with pytest.raises(InputError, match=r"academic\.toml exists"):
        copy_examples(academic, tmp_path)


def test_an_unknown_name_is_one_line_listing_what_there_is(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["examples", "nosuch"]) == 2
    err = capsys.readouterr().err
    there = "academic.toml, three_tank.toml, three_tank_interval.toml, cascaded_tanks/"
    assert err == f"etpo examples: error: no shipped example 'nosuch'; there are: {there}\n"


def test_the_plant_argument_help_points_to_etpo_examples() -> None:
    p = argparse.ArgumentParser()
    design_arguments(p)
    assert "see `etpo examples`" in p.format_help()
