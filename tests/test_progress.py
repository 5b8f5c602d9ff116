from __future__ import annotations

import logging

import pytest

from runtime import progress as prog


def test_time_left_counts_only_this_runs_rate(monkeypatch: pytest.MonkeyPatch,
                                              caplog: pytest.LogCaptureFixture) -> None:
    clock = [1000.0]
    monkeypatch.setattr(prog.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(prog, "LOG_EVERY_S", 80.0)  # one line: at the last step
    caplog.set_level(logging.INFO, logger="evtool.progress")
    # a run resumed at 100 of 200 steps: 30 s of setup, then a step every 6 s. The clock starts
    # at the first step: 10 steps in 54 s, 90 left = 8.1 min (counting the resumed 100 as this
    # run's work would say 1 min)
    with prog.progress("train", total=200, unit="steps", enabled=None, completed=100) as bar:
        clock[0] += 30.0
        for i in range(10):
            clock[0] += 6.0 if i else 0.0
            bar.advance(1)
    lines = [r.getMessage() for r in caplog.records if r.name == "evtool.progress"]
    assert lines == ["train: 110/200 steps, about 8 min left"], lines
