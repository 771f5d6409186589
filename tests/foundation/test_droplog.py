"""DropLog: the first drop of a reason is logged at once, later ones summed up once per interval, none lost."""

from __future__ import annotations

import logging
import re

import pytest

from shared.droplog import DropLog


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def _logged_total(records: list[logging.LogRecord]) -> int:
    return sum(int(getattr(r, "dropped", 0)) for r in records)


@pytest.fixture
def logger() -> logging.Logger:
    return logging.getLogger("test.droplog")


def test_first_drop_of_each_reason_is_logged_at_once(logger: logging.Logger, caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    dl = DropLog(logger, "frames", interval_s=10.0, clock_s=clock)
    with caplog.at_level(logging.WARNING, logger="test.droplog"):
        dl.note("late", 2)
        dl.note("clock", 1, detail="stamp 3 h ahead")
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 2
    assert "frames dropped: 2, reason late" in msgs[0]
    assert "reason clock (stamp 3 h ahead)" in msgs[1]
    assert all(r.levelno == logging.WARNING for r in caplog.records)


def test_a_burst_costs_one_line_per_interval_and_the_counts_add_up(
    logger: logging.Logger, caplog: pytest.LogCaptureFixture
) -> None:
    clock = FakeClock()
    dl = DropLog(logger, "inputs", interval_s=10.0, clock_s=clock)
    with caplog.at_level(logging.WARNING, logger="test.droplog"):
        for _ in range(500):  # 500 drops within 5 s: only the first one is a line of its own
            dl.note("late")
            clock.now_s += 0.01
        assert len(caplog.records) == 1
        assert dl.pending() == {"late": 499}
        clock.now_s += 6.0  # past the interval: the next drop logs the sum
        dl.note("superseded", 3)  # a new reason: its own line, and the pending sum goes with it
        dl.note("late", 1)
        clock.now_s += 10.0
        dl.tick()  # the periodic task logs what is pending once the interval is over
        dl.flush()
    lines = [r.getMessage() for r in caplog.records]
    assert _logged_total(caplog.records) == 500 + 3 + 1
    assert any(re.search(r"inputs dropped since the last report: 499 \(late 499\)", m) for m in lines)
    assert dl.pending() == {}


def test_tick_waits_for_the_interval(logger: logging.Logger, caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    dl = DropLog(logger, "inputs", interval_s=10.0, clock_s=clock)
    with caplog.at_level(logging.WARNING, logger="test.droplog"):
        dl.note("queue")
        dl.note("queue", 4)
        clock.now_s += 3.0
        dl.tick()
        assert len(caplog.records) == 1  # too early
        clock.now_s += 7.0
        dl.tick()
        dl.tick()  # nothing pending any more: no empty line
    assert len(caplog.records) == 2
    assert caplog.records[1].getMessage() == "inputs dropped since the last report: 4 (queue 4)"


def test_bad_interval_and_empty_notes(logger: logging.Logger, caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(ValueError, match="interval_s"):
        DropLog(logger, "inputs", interval_s=0.0)
    dl = DropLog(logger, "inputs")
    with caplog.at_level(logging.WARNING, logger="test.droplog"):
        dl.note("late", 0)
        dl.flush()
    assert caplog.records == []
