"""The services' log (:mod:`etpo.shared.logs`): levels filter, JSON lines parse, text keeps its form."""

from __future__ import annotations

import argparse
import io
import json
import logging
from collections.abc import Iterator
from datetime import datetime

import pytest

from etpo.shared.logs import LOG_FORMATS, LOG_LEVELS, add_log_arguments, set_plant, setup_logging


@pytest.fixture(autouse=True)
def _restore_etpo_logger() -> Iterator[None]:
    root = logging.getLogger("etpo")
    saved = (list(root.handlers), root.level, root.propagate)
    yield
    root.handlers[:], root.level, root.propagate = saved[0], saved[1], saved[2]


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
