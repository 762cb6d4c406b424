"""Per-sensor live statistics: sliding-window rates and totals (server clock, seconds)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from api.messages import Capability, Encoding, SensorKind
from api.rest import SensorInfo

RATE_WINDOW_S = 2.0
# Weight of a new sample in the exponential moving average of latency.
_LATENCY_EMA = 0.1


class RateMeter:
    """Moving average of an amount per second over the last `window_s`."""

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        self.window_s = window_s
        self._events: deque[tuple[float, float]] = deque()
        self._sum = 0.0

    def add(self, amount: float, now_s: float) -> None:
        self._events.append((now_s, amount))
        self._sum += amount
        self._prune(now_s)

    def rate(self, now_s: float) -> float:
        self._prune(now_s)
        return self._sum / self.window_s

    def _prune(self, now_s: float) -> None:
        while self._events and self._events[0][0] < now_s - self.window_s:
            self._sum -= self._events.popleft()[1]
        if not self._events:
            self._sum = 0.0


@dataclass
class SensorStats:
    percepts: RateMeter = field(default_factory=RateMeter)
    persons: RateMeter = field(default_factory=RateMeter)
    bytes_up: RateMeter = field(default_factory=RateMeter)
    bytes_down: RateMeter = field(default_factory=RateMeter)
    connected: bool = False
    encoding: Encoding | None = None
    capabilities: list[Capability] = field(default_factory=list)
    last_capture_time_s: float | None = None
    fps_reported: float = 0.0
    feedback_delay_s: float | None = None
    latency_ms: float | None = None
    sensor_latency_ms: float | None = None
    sensor_dropped_frames: int = 0
    percepts_total: int = 0
    errors_total: int = 0
    dropped_total: int = 0
    last_error: str | None = None

    def on_percepts(self, n_persons: int, n_bytes: int, capture_time_s: float, now_s: float) -> None:
        self.percepts.add(1, now_s)
        self.persons.add(n_persons, now_s)
        self.bytes_up.add(n_bytes, now_s)
        self.percepts_total += 1
        self.last_capture_time_s = capture_time_s

    def on_error(self, text: str) -> None:
        self.errors_total += 1
        self.last_error = text

    def on_sent(self, n_bytes: int, latency_s: float | None, now_s: float) -> None:
        self.bytes_down.add(n_bytes, now_s)
        if latency_s is not None:
            ms = latency_s * 1e3
            self.latency_ms = ms if self.latency_ms is None else (1 - _LATENCY_EMA) * self.latency_ms + \
                _LATENCY_EMA * ms

    def info(self, sensor_id: str, kind: SensorKind, now_s: float) -> SensorInfo:
        return SensorInfo(
            sensor_id=sensor_id, kind=kind, connected=self.connected, encoding=self.encoding,
            capabilities=list(self.capabilities),
            percepts_per_s=self.percepts.rate(now_s), persons_per_s=self.persons.rate(now_s),
            fps_reported=self.fps_reported, last_capture_time_s=self.last_capture_time_s,
            bytes_up_per_s=self.bytes_up.rate(now_s), bytes_down_per_s=self.bytes_down.rate(now_s),
            feedback_delay_s=self.feedback_delay_s, latency_ms=self.latency_ms,
            sensor_latency_ms=self.sensor_latency_ms, sensor_dropped_frames=self.sensor_dropped_frames,
            percepts_total=self.percepts_total, errors_total=self.errors_total,
            dropped_total=self.dropped_total, last_error=self.last_error,
        )
