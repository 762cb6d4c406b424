"""Prometheus text exposition (format 0.0.4) of the backend's live numbers, written by hand.

The format is a few lines of text, so no client library: histograms the hub observes into
(`HubMetrics`), and `exposition()` which turns a `MetricsSnapshot` into the text `GET /metrics` serves.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final, Protocol

from api.rest import SceneState, SensorInfo

# Fusion of a frameset takes a few ms to tens of ms; feedback arrives 20-300 ms after capture.
FUSION_BUCKETS_S = (0.001, 0.002, 0.005, 0.01, 0.02, 0.033, 0.05, 0.1, 0.2, 0.5)
LATENCY_BUCKETS_S = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0)

Labels = Mapping[str, str]


class Histogram:
    """Cumulative-bucket histogram of seconds; observe() may be called from any thread."""

    def __init__(self, buckets_s: Sequence[float]) -> None:
        if list(buckets_s) != sorted(set(buckets_s)) or not buckets_s:
            raise ValueError("buckets must be strictly increasing and non-empty")
        self.buckets_s = tuple(buckets_s)
        self._counts = [0] * (len(self.buckets_s) + 1)  # the last one is +Inf
        self._sum_s = 0.0
        self._lock = threading.Lock()

    def observe(self, value_s: float) -> None:
        if not math.isfinite(value_s):
            return
        with self._lock:
            self._counts[bisect.bisect_left(self.buckets_s, value_s)] += 1
            self._sum_s += value_s

    def snapshot(self) -> HistogramSnapshot:
        with self._lock:
            counts, total_s = list(self._counts), self._sum_s
        cumulative, running = [], 0
        for c in counts:
            running += c
            cumulative.append(running)
        return HistogramSnapshot(self.buckets_s, tuple(cumulative), total_s)


@dataclass(frozen=True)
class HistogramSnapshot:
    buckets_s: tuple[float, ...]
    cumulative_counts: tuple[int, ...]  # len(buckets_s) + 1, the last is the total count
    sum_s: float

    @property
    def count(self) -> int:
        return self.cumulative_counts[-1]


@dataclass
class HubMetrics:
    """What the hub observes as it runs (the rest of /metrics is read from its state at scrape time)."""

    fusion_s: Histogram = field(default_factory=lambda: Histogram(FUSION_BUCKETS_S))
    feedback_latency_s: Histogram = field(default_factory=lambda: Histogram(LATENCY_BUCKETS_S))


@dataclass(frozen=True)
class SensorSample:
    sensor_id: str
    percepts_per_s: float
    dropped_total: int
    errors_total: int
    connected: bool


@dataclass(frozen=True)
class MetricsSnapshot:
    sensors: Sequence[SensorSample]
    pipeline_dropped_total: int
    active_tracks: int
    sensor_connections: int
    viewer_connections: int
    fusion_s: HistogramSnapshot
    feedback_latency_s: HistogramSnapshot
    process_cpu_s: float = 0.0
    thread_cpu_s: Mapping[str, float] = field(default_factory=dict)


# The backend's long-lived worker threads, by their thread names: CPU seconds of each show what
# competes with fusion (e.g. the 3D view's feeder while a browser watches).
WATCHED_THREADS: Final = ("pipeline", "dashboard-feeder", "mapper")


def thread_cpu_seconds(names: Sequence[str] = WATCHED_THREADS) -> dict[str, float]:
    """CPU seconds (user + system) each live thread of these names has used, read from its POSIX
    CPU clock; threads that are not running are left out."""
    out: dict[str, float] = {}
    for thread in threading.enumerate():
        if thread.name in names and thread.ident is not None:
            try:
                out[thread.name] = time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
            except OSError:  # exited between enumerate() and the read
                continue
    return out


class MetricsSource(Protocol):
    """What a snapshot is read from (the Hub)."""

    metrics: HubMetrics
    scene: SceneState

    @property
    def connected_count(self) -> int: ...
    @property
    def viewer_connections(self) -> int: ...
    @property
    def pipeline_dropped_total(self) -> int: ...


def snapshot(source: MetricsSource, sensors: Sequence[SensorInfo]) -> MetricsSnapshot:
    return MetricsSnapshot(
        sensors=[SensorSample(i.sensor_id, i.percepts_per_s, i.dropped_total, i.errors_total, i.connected)
                 for i in sensors],
        pipeline_dropped_total=source.pipeline_dropped_total, active_tracks=len(source.scene.persons),
        sensor_connections=source.connected_count, viewer_connections=source.viewer_connections,
        fusion_s=source.metrics.fusion_s.snapshot(),
        feedback_latency_s=source.metrics.feedback_latency_s.snapshot(),
        process_cpu_s=time.process_time(), thread_cpu_s=thread_cpu_seconds(),
    )


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(labels: Labels) -> str:
    if not labels:
        return ""
    return "{" + ",".join(f'{k}="{_escape(v)}"' for k, v in labels.items()) + "}"


def _number(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value)) if not float(value).is_integer() else str(int(value))


def _family(name: str, kind: str, help_text: str, samples: Sequence[tuple[str, Labels, float]]) -> list[str]:
    lines = [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}"]
    lines += [f"{name}{suffix}{_labels(labels)} {_number(v)}" for suffix, labels, v in samples]
    return lines


def _histogram(name: str, help_text: str, h: HistogramSnapshot) -> list[str]:
    bounds = [*(_number(b) for b in h.buckets_s), "+Inf"]
    samples: list[tuple[str, Labels, float]] = [
        ("_bucket", {"le": le}, float(n)) for le, n in zip(bounds, h.cumulative_counts, strict=True)
    ]
    samples += [("_sum", {}, h.sum_s), ("_count", {}, float(h.count))]
    return _family(name, "histogram", help_text, samples)


def exposition(m: MetricsSnapshot) -> str:
    """The Prometheus text of one snapshot (ends with a newline, as the format requires)."""
    per_sensor = [(s, {"sensor": s.sensor_id}) for s in m.sensors]
    lines = [
        *_family("smartedge_percepts_per_second", "gauge", "Percept messages per second, by sensor.",
                 [("", lb, s.percepts_per_s) for s, lb in per_sensor]),
        *_family("smartedge_sensor_connected", "gauge", "1 while the sensor has a live session.",
                 [("", lb, float(s.connected)) for s, lb in per_sensor]),
        *_family("smartedge_dropped_messages_total", "counter",
                 "Messages dropped: by sensor (late percepts, full outgoing queue) and by the pipeline.",
                 [*(("", {"source": "sensor", **lb}, float(s.dropped_total)) for s, lb in per_sensor),
                  ("", {"source": "pipeline"}, float(m.pipeline_dropped_total))]),
        *_family("smartedge_sensor_errors_total", "counter", "Bad messages received, by sensor.",
                 [("", lb, float(s.errors_total)) for s, lb in per_sensor]),
        *_family("smartedge_active_tracks", "gauge", "Persons in the latest fused scene.",
                 [("", {}, float(m.active_tracks))]),
        *_family("smartedge_websocket_connections", "gauge", "Open WebSocket connections, by kind.",
                 [("", {"kind": "sensor"}, float(m.sensor_connections)),
                  ("", {"kind": "viewer"}, float(m.viewer_connections))]),
        *_histogram("smartedge_fusion_seconds", "Pipeline time per frameset.", m.fusion_s),
        *_family("process_cpu_seconds_total", "counter", "CPU seconds of the backend process, all threads.",
                 [("", {}, m.process_cpu_s)]),
        *_family("smartedge_thread_cpu_seconds_total", "counter", "CPU seconds of the backend's worker threads.",
                 [("", {"thread": name}, cpu_s) for name, cpu_s in sorted(m.thread_cpu_s.items())]),
        *_histogram("smartedge_feedback_latency_seconds",
                    "Capture to feedback sent, server clock, per feedback message.", m.feedback_latency_s),
    ]
    return "\n".join(lines) + "\n"
