"""The services' log (:mod:`etpo.shared.logs`): levels filter, JSON lines parse, text keeps its form."""

from __future__ import annotations

import argparse
import io
import json
import logging
from collections.abc import Iterator
from datetime import datetime

import pytest

from etpo.shared import logs
from etpo.shared.logs import (
    LOG_FORMATS,
    LOG_LEVELS,
    add_log_arguments,
    json_requested,
    log_fatal,
    set_plant,
    setup_logging,
)


@pytest.fixture(autouse=True)
def _restore_etpo_logger() -> Iterator[None]:
    root = logging.getLogger("etpo")
    saved = (list(root.handlers), root.level, root.propagate)
    module_state = (logs._context, logs._format)
    yield
    root.handlers[:], root.level, root.propagate = saved[0], saved[1], saved[2]
    logs._context, logs._format = module_state


def _emit_all(level: str, fmt: str) -> str:
    out = io.StringIO()
    setup_logging("sensor", level, fmt, stream=out)
    log = logging.getLogger("etpo.sensor")
    log.debug("d %d", 1)
    log.info("i %s", "two")
    log.warning("w")
    log.error("e")
    return out.getvalue()


@pytest.mark.parametrize(
    ("level", "shown"),
    [
        ("debug", ["d 1", "i two", "warning: w", "error: e"]),
        ("info", ["i two", "warning: w", "error: e"]),
        ("warning", ["warning: w", "error: e"]),
        ("error", ["error: e"]),
    ],
)
def test_the_log_level_filters(level: str, shown: list[str]) -> None:
    # Warnings and errors carry their level, so ``etpo demo`` can forward them (etpo/demo_progress.py).
    lines = _emit_all(level, "text").splitlines()
    assert lines == [f"etpo sensor: {m}" for m in shown]


def test_json_lines_parse_and_carry_ts_level_service_plant_message() -> None:
    out = io.StringIO()
    setup_logging("observer", "info", "json", stream=out)
    log = logging.getLogger("etpo.observer")
    log.info("before the plant is known")
    set_plant("tank-1")
    log.warning('quote " and newline\nin a message')
    log.info("a record's own plant wins", extra={"plant": "tank-2"})
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    assert len(records) == 3
    assert all(set(r) == {"ts", "level", "service", "plant", "message"} for r in records)
    assert [r["plant"] for r in records] == [None, "tank-1", "tank-2"]
    assert [r["level"] for r in records] == ["info", "warning", "info"]
    assert records[1]["message"] == 'quote " and newline\nin a message' and records[1]["service"] == "observer"
    ts = datetime.fromisoformat(records[0]["ts"])
    assert records[0]["ts"].endswith("Z") and ts.utcoffset().total_seconds() == 0


def test_an_exception_goes_into_the_json_record_not_onto_extra_lines() -> None:
    out = io.StringIO()
    setup_logging("router", "info", "json", stream=out)
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        logging.getLogger("etpo.router").exception("failed")
    (line,) = out.getvalue().splitlines()
    record = json.loads(line)
    assert record["message"] == "failed" and "RuntimeError: boom" in record["error"]


def test_setup_replaces_the_previous_configuration() -> None:
    first, second = io.StringIO(), io.StringIO()
    setup_logging("sensor", "info", "text", stream=first)
    setup_logging("sensor", "error", "json", stream=second)
    logging.getLogger("etpo.sensor").warning("w")
    logging.getLogger("etpo.sensor").error("e")
    assert first.getvalue() == ""
    assert [json.loads(x)["message"] for x in second.getvalue().splitlines()] == ["e"]


def test_flags_offer_the_levels_and_formats_and_reject_others() -> None:
    p = argparse.ArgumentParser()
    add_log_arguments(p)
    assert vars(p.parse_args([])) == {"log_level": "info", "log_format": "text"}
    assert vars(p.parse_args(["--log-level", "debug", "--log-format", "json"])) == {
        "log_level": "debug",
        "log_format": "json",
    }
    assert LOG_LEVELS == ("debug", "info", "warning", "error") and LOG_FORMATS == ("text", "json")
    with pytest.raises(SystemExit):
        p.parse_args(["--log-level", "trace"])
    with pytest.raises(ValueError, match="unknown log level"):
        setup_logging("sensor", "verbose", "text")


@pytest.mark.parametrize(
    ("argv", "wanted"),
    [
        (["d.toml", "--log-format", "json", "-m", "client"], True),
        (["d.toml", "--log-format=json"], True),
        (["--log-f", "json", "d.toml"], True),  # argparse's abbreviation, as the service's own parser allows
        (["d.toml", "--log-format", "text"], False),
        (["d.toml"], False),
        (["d.toml", "--log-format", "xml"], False),  # the flag itself is wrong: its usage error stays text
        (["--log", "json"], False),  # ambiguous (--log-level or --log-format)
    ],
)
def test_json_requested_reads_the_log_format_ahead_of_the_full_parse(argv: list[str], wanted: bool) -> None:
    assert json_requested(argv) is wanted


def test_log_fatal_before_setup_writes_one_json_error_record(capsys: pytest.CaptureFixture[str]) -> None:
    """A usage error comes before the service set up its log: the record is JSON all the same."""
    logs._format = logs._context = None
    log_fatal("sensor", "argument --speed: invalid float value: 'fast' (see --help)")
    (line,) = capsys.readouterr().err.splitlines()
    record = json.loads(line)
    assert (record["level"], record["service"], record["plant"]) == ("error", "sensor", None)
    assert record["message"] == "argument --speed: invalid float value: 'fast' (see --help)"


def test_log_fatal_goes_through_the_services_json_log_with_its_plant() -> None:
    out = io.StringIO()
    setup_logging("observer", "warning", "json", stream=out)
    set_plant("tank-3")
    logging.getLogger("etpo.zenoh").warning("waiting")
    log_fatal("observer", "cannot open the observer's Zenoh session")
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [(r["level"], r["plant"]) for r in records] == [("warning", "tank-3"), ("error", "tank-3")]


def test_log_fatal_after_a_text_setup_still_writes_json(capsys: pytest.CaptureFixture[str]) -> None:
    """The counterpart: a text log is not reused for the JSON error (it would give a text line)."""
    text = io.StringIO()
    setup_logging("sensor", "info", "text", stream=text)
    log_fatal("sensor", "boom")
    assert text.getvalue() == ""
    assert json.loads(capsys.readouterr().err)["message"] == "boom"
