"""How often this machine itself stops running processes: the context for wall-clock latencies.

A probe process wakes every TICK_S and notes each time it woke late. Run with real-time
priority (SCHED_FIFO, when the user may), it preempts every ordinary process, so what it misses
is time the machine ran nothing of ours — on a virtual machine, its vCPUs descheduled by the host.
On the shared 2-core VM this project is measured on, such probes on an *idle* machine, one per
vCPU pinned, saw both vCPUs stop at the same instants, at a ~1 Hz rhythm, 5-7 % of the time, in
gaps of up to 100-175 ms that the VM's `steal` counter does not show. Idle (20 s), a job of 5 / 10
ms of running time started at every 30 Hz instant would take 11.8 / 16.8 ms at p95 on those gaps
alone; during a 16-sensor `bench loop` run the machine stalls more (5.6-8 %) and the same jobs take
9-23 / 25-31 ms.

The benches run the probe through their measurement window (`StallProbe`) and report, beside the
measured round trips, the same round trips less the stalled time inside each (`less_stalled_ms`):
what the software took while the machine was running it (everything that queued up behind a
stall stays counted: only the stall itself is taken out), and the floor the window's stalls set:
the p95 duration of a 5 / 10 ms job started at every 30 Hz instant (`job_latency_s`). 16 sensor
processes on 2 cores need about 8-10 ms of the machine per instant before the last percept of it
is even built.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

TICK_S = 0.002  # the probe's sleep (at 1 ms the Python loop cost ~4 % of a core, inside the window)
LATE_MIN_S = 0.001  # a wake-up this much later than asked is a gap (timer slack is ~50 µs)
STALL_MIN_MS = 10.0  # gaps counted in `per_s` (the ones that matter at 30 Hz)
FLOOR_RATE_HZ = 30.0  # the grid of the stall floor's jobs (Stalls.summary)
FLOOR_JOBS_MS = (5, 10)  # their running times


@dataclass(frozen=True)
class Stalls:
    """Gaps the probe saw, wall clock (time.time(), the clock of capture and arrival stamps)."""

    gaps_s: NDArray[np.float64]  # (G, 2) [start, end], sorted, disjoint
    start_s: float
    end_s: float
    realtime: bool  # the probe ran SCHED_FIFO: gaps are the machine's, not our own load

    def to_json(self) -> dict[str, object]:
        return {"start_s": self.start_s, "end_s": self.end_s, "realtime": self.realtime,
                "gaps_s": self.gaps_s.round(6).tolist()}

    @classmethod
    def from_json(cls, d: dict[str, object]) -> Stalls:
        return cls(np.asarray(d["gaps_s"], dtype=np.float64).reshape(-1, 2), float(d["start_s"]),  # type: ignore[arg-type]
                   float(d["end_s"]), bool(d["realtime"]))  # type: ignore[arg-type]

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json()))

    def summary(self, min_gap_ms: float = STALL_MIN_MS, rate_hz: float = FLOOR_RATE_HZ) -> dict[str, object]:
        """per_s (gaps ≥ min_gap_ms), max_ms, stalled_percent, realtime, and job_p95_ms: the p95
        time a job of 5 / 10 ms of running time takes when started at every instant of a rate_hz
        grid through the span (job_latency_s) — what the stalls alone do to such a loop."""
        span_s = max(self.end_s - self.start_s, 1e-9)
        dur_ms = np.diff(self.gaps_s, axis=1)[:, 0] * 1e3 if len(self.gaps_s) else np.zeros(0)
        big = dur_ms[dur_ms >= min_gap_ms]
        instants_s = np.arange(self.start_s, self.end_s - 0.5, 1.0 / rate_hz)  # jobs end inside the span
        job_p95 = {str(w): round(float(np.percentile(job_latency_s(self.gaps_s, instants_s, w / 1e3), 95)) * 1e3, 1)
                   if len(instants_s) else None for w in FLOOR_JOBS_MS}
        return {"per_s": round(len(big) / span_s, 2), "max_ms": round(float(dur_ms.max(initial=0.0)), 1),
                "stalled_percent": round(float(dur_ms.sum()) / 1e3 / span_s * 100, 2),
                "realtime": self.realtime, "job_p95_ms": job_p95}


def stalls_text(s: dict[str, object] | None) -> str:
    """One table cell for Stalls.summary() (None: the probe gave nothing)."""
    if s is None:
        return "— (probe failed)"
    how = "real-time probe" if s["realtime"] else "ordinary-priority probe: includes our own load"
    jobs = s["job_p95_ms"]
    assert isinstance(jobs, dict)
    floor = ", ".join(f"a {w} ms job p95 {v} ms" for w, v in jobs.items())
    return (f"{s['stalled_percent']} % of the time, {s['per_s']}/s ≥ {STALL_MIN_MS:g} ms, max {s['max_ms']} ms "
            f"({how}); at every {FLOOR_RATE_HZ:g} Hz instant {floor}")


def _gap_arrays(gaps_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Sorted, disjoint gaps (G, 2) → their starts, durations, and the stalled time before each
    (G + 1: before gap k, the last entry is the total)."""
    gaps = np.asarray(gaps_s, dtype=np.float64).reshape(-1, 2)
    starts, durations = gaps[:, 0], gaps[:, 1] - gaps[:, 0]
    return starts, durations, np.concatenate([[0.0], np.cumsum(durations)])


def stalled_before_s(gaps_s: ArrayLike, t_s: ArrayLike) -> NDArray[np.float64]:
    """S(t): the stalled time before each t, given sorted, disjoint gaps (G, 2)."""
    starts, durations, before = _gap_arrays(gaps_s)
    t = np.asarray(t_s, dtype=np.float64)
    if len(starts) == 0:
        return np.zeros(t.shape)
    k = np.searchsorted(starts, t, side="right")  # gaps starting at or before t
    last = np.maximum(k - 1, 0)
    inside = np.where(k > 0, np.clip(t - starts[last], 0.0, durations[last]), 0.0)
    return np.where(k > 0, before[last], 0.0) + inside


def stalled_s_between(gaps_s: ArrayLike, from_s: ArrayLike, to_s: ArrayLike) -> NDArray[np.float64]:
    """Stalled time inside each window [from_s, to_s] (shapes broadcast): S(to) − S(from)."""
    a, b = np.broadcast_arrays(np.asarray(from_s, dtype=np.float64), np.asarray(to_s, dtype=np.float64))
    return np.maximum(stalled_before_s(gaps_s, b) - stalled_before_s(gaps_s, a), 0.0)


def job_latency_s(gaps_s: ArrayLike, start_s: ArrayLike, work_s: float) -> NDArray[np.float64]:
    """How long a job needing `work_s` of running time takes from each start, on a machine that
    stops during the gaps (and runs it at once otherwise): the floor the stalls alone set.

    The running time before x is U(x) = x − S(x), flat inside gaps; the job ends at the first x with
    U(x) = U(start) + work: between gap k−1 and gap k, x = u + (stalled time before gap k)."""
    if work_s < 0:
        raise ValueError("work_s must be non-negative")
    starts, _, before = _gap_arrays(gaps_s)
    t = np.asarray(start_s, dtype=np.float64)
    u = t - stalled_before_s(gaps_s, t) + work_s
    # Gaps whose start U(s_k) ≤ u: a job that reaches u at a gap's start runs on after that gap
    # (a zero-work job started inside a gap ends at its end, never before its own start).
    k = np.searchsorted(starts - before[:-1], u, side="right")
    return u + before[k] - t


def less_stalled_ms(round_trip_ms: Sequence[float], arrival_s: Sequence[float], stalls: Stalls) -> list[float]:
    """Round trips (ending at arrival_s) less the machine-stall time inside each."""
    rt_ms = np.asarray(round_trip_ms, dtype=np.float64)
    end_s = np.asarray(arrival_s, dtype=np.float64)
    return list(rt_ms - stalled_s_between(stalls.gaps_s, end_s - rt_ms / 1e3, end_s) * 1e3)


def _become_realtime() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(os.sched_get_priority_min(os.SCHED_FIFO)))
        return True
    except (AttributeError, OSError):  # not Linux, or not allowed: an ordinary process
        return False


def probe(stop_readable: object, tick_s: float = TICK_S, late_min_s: float = LATE_MIN_S,
          started: Callable[[bool], None] | None = None) -> Stalls:
    """Sleep `tick_s` at a time (in select() on `stop_readable`) until it becomes readable (data or
    EOF); every wake-up later than late_min_s past its tick is a gap [asked wake-up, actual].
    `started(realtime)` is called once the probe is about to watch."""
    realtime = _become_realtime()
    if started is not None:
        started(realtime)
    gaps: list[tuple[float, float]] = []
    start_s = time.time()
    while True:
        t0 = time.time()
        ready, _, _ = select.select([stop_readable], [], [], tick_s)
        t1 = time.time()
        if ready:
            break
        if t1 - t0 >= tick_s + late_min_s:
            gaps.append((t0 + tick_s, t1))
    return Stalls(np.asarray(gaps, dtype=np.float64).reshape(-1, 2), start_s, time.time(), realtime)


class StallProbe:
    """The probe in its own process (no GIL shared with the bench) for the `with` block's span:
    `with StallProbe() as p: …` then `p.stalls`."""

    def __init__(self) -> None:
        self.stalls: Stalls | None = None
        self._proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> StallProbe:
        self._proc = subprocess.Popen([sys.executable, "-m", "smartedge.bench.stalls"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self._proc.stdout is not None
        self._proc.stdout.readline()  # "watching": the span measured starts now
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._proc is not None
        try:  # stdin closed (EOF): the probe stops and prints what it saw
            out, _ = self._proc.communicate(input="", timeout=10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.communicate()
            return
        if self._proc.returncode == 0 and out.strip():
            self.stalls = Stalls.from_json(json.loads(out.strip().splitlines()[-1]))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m smartedge.bench.stalls",
        description=f"Note every {TICK_S * 1e3:g} ms tick this process woke up late, until stdin closes: "
                    "prints a line {watching} when it starts, then the gaps as one JSON line "
                    "{start_s, end_s, realtime, gaps_s} (wall-clock seconds).")
    parser.parse_args(argv)
    s = probe(sys.stdin, started=lambda realtime: print(json.dumps({"watching": True, "realtime": realtime}),
                                                       flush=True))
    print(json.dumps(s.to_json()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
