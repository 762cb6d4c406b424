"""The machine-stall probe counts the gaps of a busy loop."""

from __future__ import annotations

import itertools
import time

import pytest

from smartedge.bench import stalls


def test_gaps_at_or_above_the_threshold_are_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    # A clock stepping 1 ms, with a 25 ms and a 12 ms jump: two stalls in the 1 s the loop spins.
    steps = itertools.chain([0.0], itertools.accumulate(
        [0.001] * 400 + [0.025] + [0.001] * 300 + [0.012] + [0.001] * 400))
    monkeypatch.setattr(time, "perf_counter", lambda: next(steps))
    out = stalls.measure_stalls(duration_s=1.0, min_gap_ms=10.0)
    assert out["max_ms"] == pytest.approx(25.0, abs=0.1)
    assert out["per_s"] == pytest.approx(2.0, abs=0.01)
    assert out["total_ms_per_s"] == pytest.approx(37.0, abs=0.1)
    with pytest.raises(ValueError):
        stalls.measure_stalls(0.0)
