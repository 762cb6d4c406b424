"""The machine-stall probe: the stalled time inside windows, and the probe process itself."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from smartedge.bench import stalls

GAPS_S = np.array([[1.0, 1.1], [2.0, 2.05], [3.0, 3.2]])


def test_stalled_time_is_the_overlap_of_each_window_with_the_gaps() -> None:
    from_s = np.array([0.0, 1.05, 0.5, 2.01, 2.06, 3.1, 4.0, 0.0])
    to_s = np.array([0.9, 1.5, 2.5, 2.02, 2.9, 3.15, 5.0, 10.0])
    got = stalls.stalled_s_between(GAPS_S, from_s, to_s)
    # Brute force: sample each window finely and count the samples inside a gap.
    t = np.linspace(0.0, 10.0, 1_000_001)
    in_gap = np.any((t[:, None] >= GAPS_S[:, 0]) & (t[:, None] < GAPS_S[:, 1]), axis=1)
    dt = t[1] - t[0]
    want = [in_gap[(t >= a) & (t < b)].sum() * dt for a, b in zip(from_s, to_s, strict=True)]
    np.testing.assert_allclose(got, want, atol=2e-5)
    np.testing.assert_allclose(got[[0, 1, 2, 6, 7]], [0.0, 0.05, 0.15, 0.0, 0.35], atol=1e-12)
    assert stalls.stalled_s_between(np.zeros((0, 2)), from_s, to_s).tolist() == [0.0] * len(from_s)


def test_round_trips_lose_only_the_stalled_time_inside_them() -> None:
    s = stalls.Stalls(GAPS_S, 0.0, 10.0, realtime=True)
    # 250 ms ending at 3.25 s spans the 200 ms gap at 3.0 s; 20 ms ending at 1.5 s spans none.
    out = stalls.less_stalled_ms([250.0, 20.0], [3.25, 1.5], s)
    np.testing.assert_allclose(out, [50.0, 20.0])


def test_a_job_runs_only_outside_the_gaps() -> None:
    starts = np.array([0.5, 0.95, 1.02, 1.99, 2.0, 2.04, 3.19, 5.0])
    got = stalls.job_latency_s(GAPS_S, starts, 0.03)
    # 0.5: clear; 0.95: 0.05 s of work before the gap at 1.0 → 0.03 done at 0.98; 1.02: waits to 1.1;
    # 1.99: 0.01 s, the 0.05 s gap at 2.0, then 0.02 s (2.07); 2.0 and 2.04: from 2.05; 3.19: to 3.2 then 0.03.
    np.testing.assert_allclose(got, [0.03, 0.03, 0.11, 0.08, 0.08, 0.04, 0.04, 0.03], atol=1e-12)
    # A job spanning several gaps: 0.9 → 0.1 s by 1.0, the 0.1 s gap, 0.9 s by 2.0, 0.05 s gap, 0.1 s more.
    np.testing.assert_allclose(stalls.job_latency_s(GAPS_S, [0.9], 1.1), [1.25], atol=1e-12)
    np.testing.assert_allclose(stalls.job_latency_s(np.zeros((0, 2)), [1.0, 2.0], 0.01), [0.01, 0.01])
    # No work: done at once outside a gap, at the gap's end inside one (touching gaps: the last end).
    np.testing.assert_allclose(stalls.job_latency_s(GAPS_S, [0.5, 1.05, 1.0], 0.0), [0.0, 0.05, 0.1], atol=1e-12)
    np.testing.assert_allclose(stalls.job_latency_s([[1.0, 1.1], [1.1, 1.2]], [1.15], 0.0), [0.05], atol=1e-12)
    with pytest.raises(ValueError):
        stalls.job_latency_s(GAPS_S, [0.0], -1.0)


def test_summary_counts_big_gaps_the_stalled_share_and_the_floor() -> None:
    summary = stalls.Stalls(GAPS_S, 0.0, 10.0, realtime=False).summary(min_gap_ms=60.0)
    jobs = summary["job_p95_ms"]
    assert {k: v for k, v in summary.items() if k != "job_p95_ms"} == {
        "per_s": 0.2, "max_ms": 200.0, "stalled_percent": 3.5, "realtime": False}
    # 285 instants, of which the few that start in or just before a gap are slowed.
    assert jobs == {"5": 5.0, "10": 10.0}
    heavy = stalls.Stalls(np.array([[k + 0.5, k + 0.6] for k in range(10)]), 0.0, 10.0, realtime=True)
    assert heavy.summary()["job_p95_ms"]["5"] > 50.0  # 10 % of the time stalled: p95 inside the gaps
    assert "includes our own load" in stalls.stalls_text(summary)
    assert stalls.stalls_text(None).startswith("—")


def test_probe_process_reports_when_it_starts_and_what_it_saw_when_stdin_closes() -> None:
    with subprocess.Popen([sys.executable, "-m", "smartedge.bench.stalls"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) as proc:
        assert proc.stdout is not None
        assert json.loads(proc.stdout.readline())["watching"] is True
        out, _ = proc.communicate(input="", timeout=10)
    assert proc.returncode == 0
    d = json.loads(out.strip().splitlines()[-1])
    assert d["end_s"] >= d["start_s"] and isinstance(d["realtime"], bool)
    gaps = np.asarray(d["gaps_s"]).reshape(-1, 2)
    assert np.all(gaps[:, 1] > gaps[:, 0]) and np.all(np.diff(gaps[:, 0]) > 0)


def test_stall_probe_context_gives_stalls_spanning_the_block() -> None:
    with stalls.StallProbe() as probe:
        pass
    assert probe.stalls is not None
    assert probe.stalls.end_s >= probe.stalls.start_s


def test_probe_notes_a_wake_up_later_than_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    late_s = 0.03
    # A clock that jumps 30 ms across one select(): one gap from the asked wake-up to the real one.
    clock = iter([100.0, 100.0, 100.001, 100.001, 100.001 + stalls.TICK_S + late_s, 100.05, 100.06, 100.07])
    monkeypatch.setattr(stalls.time, "time", lambda: next(clock))
    calls = iter([([], [], []), ([], [], []), ([object()], [], [])])
    monkeypatch.setattr(stalls.select, "select", lambda *a: next(calls))
    monkeypatch.setattr(stalls, "_become_realtime", lambda: False)
    s = stalls.probe(object())
    assert s.gaps_s.shape == (1, 2)
    np.testing.assert_allclose(s.gaps_s[0], [100.001 + stalls.TICK_S, 100.001 + stalls.TICK_S + late_s])
