"""bench loop's latency split: the recordings' build times joined to the feedback logs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from smartedge.bench.loop import _latency_split_ms, _window_records


def _write(path: Path, lines: list[dict[str, float]]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    return path


def test_split_joins_each_feedback_to_its_percepts_and_keeps_the_window(tmp_path: Path) -> None:
    t = 1_700_000_000.0
    built = {t + 0.0: t + 0.002, t + 0.1: t + 0.104, t + 5.0: t + 5.001}  # the last: outside the window
    log = _write(tmp_path / "a.fb.jsonl", [
        {"source_capture_time_s": t + 0.0, "server_time_s": t + 0.010, "arrival_time_s": t + 0.011},
        {"source_capture_time_s": t + 0.1, "server_time_s": t + 0.110, "arrival_time_s": t + 0.113},
        {"source_capture_time_s": t + 0.2, "server_time_s": t + 0.21, "arrival_time_s": t + 0.22},  # no percepts
        {"source_capture_time_s": t + 5.0, "server_time_s": t + 5.01, "arrival_time_s": t + 5.02},
    ])
    split = _latency_split_ms([built], _window_records([log], t, t + 1.0))
    assert split["sensor"] == {"p50": pytest.approx(3.0, abs=1e-3), "p95": pytest.approx(3.9, abs=1e-3)}
    assert split["backend"]["p50"] == pytest.approx(7.0, abs=1e-3)
    assert split["down"]["p50"] == pytest.approx(2.0, abs=1e-3)
    assert _latency_split_ms([{}], _window_records([log], t, t + 1.0))["sensor"] == {"p50": None, "p95": None}
    missing = _window_records([tmp_path / "missing"], t, t + 1.0)
    assert _latency_split_ms([built], missing)["down"] == {"p50": None, "p95": None}
