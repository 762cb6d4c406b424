"""Feeds the dashboard from a "latest state" slot in its own daemon thread, at a throttled rate.

The producer (the hub, at the fusion rate) only swaps a reference under a lock, so fusion never
waits for drawing; states submitted faster than `max_rate_hz` coalesce to the newest one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from api.camera import CameraModel
from api.messages import Feedback, Percepts
from api.rest import SceneState

log = logging.getLogger(__name__)

DEFAULT_MAX_RATE_HZ = 15.0
# A persistent fault would otherwise log at the draw rate; stats() keeps counting after this.
LOGGED_ERRORS = 10


class SceneSink(Protocol):
    """What the feeder draws into; Dashboard is one."""

    def update(
        self, cameras: Mapping[str, CameraModel], scene: SceneState, sensor_status: Mapping[str, str],
        percepts: Mapping[str, Percepts] | None = None, feedback: Mapping[str, Feedback] | None = None,
    ) -> None: ...


@dataclass(frozen=True)
class _State:
    cameras: Mapping[str, CameraModel]
    scene: SceneState
    sensor_status: Mapping[str, str]
    percepts: Mapping[str, Percepts] | None
    feedback: Mapping[str, Feedback] | None


@dataclass(frozen=True)
class FeederStats:
    submitted: int
    drawn: int
    errors: int


class DashboardFeeder:
    """Throttled, coalescing hand-off from the fusion thread to a SceneSink.

    The mappings passed to submit() are drawn later on the feeder thread, so the caller must not
    mutate them afterwards (pass fresh dicts or read-only snapshots).
    """

    def __init__(self, sink: SceneSink, max_rate_hz: float = DEFAULT_MAX_RATE_HZ) -> None:
        if max_rate_hz <= 0:
            raise ValueError("max_rate_hz must be positive")
        self._sink = sink
        self._min_interval_s = 1.0 / max_rate_hz
        self._cond = threading.Condition()
        self._latest: _State | None = None
        self._stopping = False
        self._submitted = 0
        self._drawn = 0
        self._errors = 0
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        with self._cond:
            if self._thread is not None:
                raise RuntimeError("feeder already started")
            self._stopping = False
            self._thread = threading.Thread(target=self._run, name="dashboard-feeder", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop after the update in flight (if any); pending states are dropped. Idempotent."""
        with self._cond:
            thread, self._thread = self._thread, None
            self._stopping = True
            self._cond.notify_all()
        if thread is not None:
            thread.join(timeout_s)

    def submit(
        self, cameras: Mapping[str, CameraModel], scene: SceneState, sensor_status: Mapping[str, str],
        percepts: Mapping[str, Percepts] | None = None, feedback: Mapping[str, Feedback] | None = None,
    ) -> None:
        """Replace the pending state; never blocks on drawing. `percepts` / `feedback`: each sensor's
        latest (messages are immutable once received, so a shallow dict copy is a safe snapshot)."""
        with self._cond:
            self._latest = _State(cameras, scene, sensor_status, percepts, feedback)
            self._submitted += 1
            self._cond.notify()

    def stats(self) -> FeederStats:
        with self._cond:
            return FeederStats(self._submitted, self._drawn, self._errors)

    def _run(self) -> None:
        next_draw_s = time.monotonic()
        while True:
            with self._cond:
                while self._latest is None and not self._stopping:
                    self._cond.wait()
                # Throttle: wait out the interval since the last draw; submits meanwhile coalesce.
                while not self._stopping and (delay_s := next_draw_s - time.monotonic()) > 0:
                    self._cond.wait(delay_s)
                if self._stopping:
                    return
                state, self._latest = self._latest, None
            assert state is not None
            next_draw_s = time.monotonic() + self._min_interval_s
            try:
                self._sink.update(
                    state.cameras, state.scene, state.sensor_status, state.percepts, state.feedback
                )
                ok = True
            except Exception:
                # A bad frame must not end the live view; the next state may draw fine.
                ok = False
                if self._errors < LOGGED_ERRORS:
                    log.exception("dashboard update failed (only the first %d are logged)", LOGGED_ERRORS)
            with self._cond:
                if ok:
                    self._drawn += 1
                else:
                    self._errors += 1
