"""The pieces of `etpo demo` that need no network: progress line, warning filter, log tail, report."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from etpo.demo import example_design
from etpo.demo_progress import PLAIN_INTERVAL, TTY_INTERVAL, Progress, is_warning
from etpo.demo_report import REPORT_KEYS, build_report, format_report
from etpo.log_tail import LogTail
from etpo.shared import logs
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import EstimateMessage, EstimateStatus


def _est(t: float, seq: int, status: EstimateStatus = EstimateStatus.GUARANTEED) -> EstimateMessage:
    z = np.zeros(2)
    return EstimateMessage(1, seq, t, status, z + 1, z, z + 0.5)


@pytest.mark.parametrize(
    "line",
    [
        "etpo observer: warning: zenoh reports 3 sample(s) of academic lost for good",
        "etpo observer: error: internal error on a message for etpo/a/y (further ones counted)",
        "telemetry degraded: --rerun spawn needs a display (DISPLAY is unset); use --rerun serve",
        "[2026-12-17T04:00:00Z WARN  re_sdk::grpc] connection refused",
        "Traceback (most recent call last):",
    ],
)
def test_warnings_and_errors_of_the_children_are_picked_out(line: str) -> None:
    assert is_warning(line)


@pytest.mark.parametrize(
    "line",
    [
        "etpo observer: following academic (design 045cc60ae223739b), estimates on etpo/academic/estimate",
        "  estimation error at T     |midpoint - x| = 6.771e-04",  # the word, not a level
        "etpo sensor: publishing on etpo/academic/y; a warning about nothing",
        "rerun: joining the web viewer already listening on 127.0.0.1:9876",
    ],
)
def test_ordinary_lines_are_not_warnings(line: str) -> None:
    assert not is_warning(line)


def test_the_services_mark_their_warnings_in_the_log_line(capsys: pytest.CaptureFixture[str]) -> None:
    logs.setup_logging("observer", "info", "text")
    try:
        log = logging.getLogger("etpo.test")
        log.info("now following plant academic")
        log.warning("zenoh reports %d sample(s) lost", 2)
        err = capsys.readouterr().err.splitlines()
    finally:
        logging.getLogger("etpo").handlers.clear()  # leave the root logger as it was
    assert err == [
        "etpo observer: now following plant academic",
        "etpo observer: warning: zenoh reports 2 sample(s) lost",
    ]
    assert [is_warning(line) for line in err] == [False, True]


def test_progress_counts_samples_and_time_from_the_estimates() -> None:
    p = Progress(horizon=10.0, tty=False)
    assert "0 samples received, status waiting" in p.line(0.0)
    for m in (_est(2.0, 3), _est(4.5, 6), _est(4.0, 5, EstimateStatus.GAP)):  # the last one is older
        p.update(m)
    assert p.line(3.21) == ("etpo demo: plant t = 4.5 / 10 s (45 %), 7 samples received, status guaranteed, 3.2 s wall")


def test_plain_progress_lines_come_every_few_seconds_and_end_once() -> None:
    p = Progress(horizon=10.0, tty=False)
    assert p.due(100.0) and not p.due(100.0 + PLAIN_INTERVAL - 0.01) and p.due(100.0 + PLAIN_INTERVAL)
    assert p.render(1.0).endswith("\n") and "\r" not in p.render(1.0)
    assert not p.due(0.0, final=True)  # nothing new since the last line
    p.update(_est(10.0, 26, EstimateStatus.ENDED))
    assert p.due(0.0, final=True)
    assert p.clear() == ""


def test_on_a_terminal_the_line_is_redrawn_in_place_every_second() -> None:
    p = Progress(horizon=10.0, tty=True)
    assert p.due(5.0) and not p.due(5.0 + TTY_INTERVAL / 2) and p.due(5.0 + TTY_INTERVAL)
    long = p.render(100.0)
    p.update(_est(1.0, 0))
    short = p.render(1.0)
    assert long.startswith("\r") and short.startswith("\r") and "\n" not in long + short
    assert len(short) >= len(long)  # padded over the longer previous line
    assert p.clear() == "\n" and p.clear() == ""


def test_the_log_tail_returns_each_complete_line_once(tmp_path: Path) -> None:
    path = tmp_path / "child.log"
    tail = LogTail(path)
    assert tail.new_lines() == []  # not there yet
    path.write_bytes(b"one\ntw")
    assert tail.new_lines() == ["one"]
    with open(path, "ab") as f:
        f.write(b"o\r\nthree")
    assert tail.new_lines() == ["two"]
    assert tail.flush() == ["three"] and tail.flush() == []


def _summaries(design, sent: int, ended: bool = True) -> tuple[dict, dict]:
    x_T = SampleSource(design).final_state
    sensor = {
        "plant_id": "academic",
        "samples_sent": sent,
        "final_state": list(x_T),
        "horizon": 10.0,
        "payload_bytes": 39 * sent,
        "bytes_per_sample": 39.0,
        "status_messages": 2,
        "status_bytes": 112,
        "periodic_equivalent": 11,
        "period": 1.0,
        "saving_percent": -145.5,
    }
    final = {"midpoint": list(x_T + 1e-3)}
    plant = {"received": {"accepted": 27}, "final": final, "ended": ended, "status": "ended", "overtaken": 0}
    return sensor, {"plants": {"academic": plant}}


def _around_truth(design, below: float, above: float) -> list[EstimateMessage]:
    truth = SampleSource(design)
    out = []
    for k, t in enumerate(np.linspace(0, 10, 21)):
        x = truth.state_at(t)
        out.append(EstimateMessage(1, k, float(t), EstimateStatus.GUARANTEED, x + above, x - below, x))
    return out


def test_the_report_says_the_bracket_held_only_when_it_did() -> None:
    design = example_design("academic", "paper")
    sensor, observer = _summaries(design, 27)
    good = build_report(design, "academic", 1.0, sensor, observer, _around_truth(design, 0.1, 0.1))
    assert list(good) == list(REPORT_KEYS)
    assert good["ok"] and good["bracket_held"] and good["estimate_times"] == 21
    assert good["estimation_error"] == pytest.approx(np.sqrt(2) * 1e-3)
    assert "held at all 21 estimate times" in format_report(good) and "(equal)" in format_report(good)
    # The must-break case: a lower bound above the true state.
    bad = build_report(design, "academic", 1.0, sensor, observer, _around_truth(design, -0.05, 0.1))
    assert not bad["ok"] and not bad["bracket_held"] and bad["bracket_min_margin"] == pytest.approx(-0.05)
    assert "BROKEN" in format_report(bad)
    # And counts that differ.
    short = build_report(design, "academic", 1.0, *_summaries(design, 28), _around_truth(design, 0.1, 0.1))
    assert not short["ok"] and "(DIFFERENT)" in format_report(short)
