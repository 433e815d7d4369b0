"""The observer's wait for its next sample (observer_service/idle_wait.py): block at once, or poll first.

A stand-in channel records which call delivered: with a spin, an item that comes during it is taken by
``try_recv`` and ``recv`` is never called (the thread never blocked); without a spin, or once the spin ran
out, ``recv`` is; the CLI refuses a bad ``--idle-spin`` in one line.
"""

from __future__ import annotations

import time
from typing import Any

import pytest

from etpo.cli import main
from etpo.observer_service.idle_wait import next_sample


class _Channel:
    """Empty until ``ready_after`` seconds from its creation, then holds one item."""

    def __init__(self, ready_after: float) -> None:
        self.ready_at = time.perf_counter() + ready_after
        self.polls = 0
        self.blocked = 0

    def try_recv(self) -> Any:
        self.polls += 1
        return "sample" if time.perf_counter() >= self.ready_at else None

    def recv(self) -> Any:
        self.blocked += 1
        time.sleep(max(0.0, self.ready_at - time.perf_counter()))
        return "sample"


def test_an_item_that_comes_within_the_spin_is_polled_never_waited_for() -> None:
    ch = _Channel(ready_after=0.002)
    assert next_sample(ch, 0.05) == "sample"
    assert ch.blocked == 0 and ch.polls > 1


def test_no_spin_blocks_at_once_and_a_spent_spin_blocks_after_it() -> None:
    ch = _Channel(ready_after=0.0)
    assert next_sample(ch, 0.0) == "sample" and ch.polls == 0 and ch.blocked == 1
    late = _Channel(ready_after=0.05)
    t0 = time.perf_counter()
    assert next_sample(late, 0.005) == "sample"
    assert late.blocked == 1 and late.polls > 1 and time.perf_counter() - t0 >= 0.045


@pytest.mark.parametrize("value", ["-1", "nan", "2e6"])
def test_a_bad_idle_spin_is_one_line_and_exit_2(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    from etpo.resources import example_plant

    assert main(["observer", str(example_plant("academic.toml")), "--idle-spin", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--idle-spin" in err[0]
