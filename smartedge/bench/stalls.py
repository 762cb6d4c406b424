"""How often this machine itself stops running a process: the context for wall-clock latencies.

A busy loop that only reads the clock sees a gap wherever the process did not run — other
processes, or the virtual machine's vCPU descheduled by its host. On the shared 2-core VM this
project is measured on, an idle machine showed 10-75 ms gaps at roughly 1 Hz; a 30 Hz loop whose
feedback waits for the slowest of 16 processes meets every one of them.
"""

from __future__ import annotations

import time

STALL_MIN_MS = 10.0


def measure_stalls(duration_s: float = 3.0, min_gap_ms: float = STALL_MIN_MS) -> dict[str, float]:
    """Spin for `duration_s` on one core reading time.perf_counter(); gaps ≥ min_gap_ms between
    two reads are stalls. Returns {"per_s", "max_ms", "total_ms_per_s"}."""
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    gaps_ms: list[float] = []
    start = last = time.perf_counter()
    end = start + duration_s
    while last < end:
        now = time.perf_counter()
        if (gap_ms := (now - last) * 1e3) >= min_gap_ms:
            gaps_ms.append(gap_ms)
        last = now
    span_s = last - start
    return {"per_s": round(len(gaps_ms) / span_s, 2), "max_ms": round(max(gaps_ms, default=0.0), 1),
            "total_ms_per_s": round(sum(gaps_ms) / span_s, 1)}
