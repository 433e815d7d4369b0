"""Bad design and plant files: one clear line and exit code 2 each, never a traceback; and the
table of docs/reliability.md is exactly what these cases produce (issue 8)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from bad_inputs import BEGIN, CASES, END, BadFile, render, run_case

DOC = Path(__file__).resolve().parent.parent / "docs" / "reliability.md"


@pytest.mark.parametrize("case", CASES, ids=[f"{i + 1}-{c.what}" for i, c in enumerate(CASES)])
def test_each_bad_file_gets_one_line_and_exit_2(case: BadFile, tmp_path: Path) -> None:
    rc, err, out = run_case(case, tmp_path)
    assert rc == 2, (rc, err, out)
    assert len(err) == 1, err
    assert case.expect in err[0] and "Traceback" not in err[0], err
    if case.command[0] == "observer":  # the sensor reads design files through the same code
        sensor = dataclasses.replace(case, command=("sensor", *case.command[1:]))
        (tmp_path / "again").mkdir()
        rc2, err2, _ = run_case(sensor, tmp_path / "again")
        assert rc2 == 2 and err2 == [err[0].replace("etpo observer:", "etpo sensor:", 1)], err2


def test_the_table_in_docs_reliability_is_generated_from_these_cases() -> None:
    text = DOC.read_text()
    assert BEGIN in text and END in text, f"{DOC} lacks the table markers"
    table = text.split(BEGIN, 1)[1].split(END, 1)[0].strip()
    assert table == render(), "docs/reliability.md is out of date: run `python tests/bad_inputs.py` and paste it"
