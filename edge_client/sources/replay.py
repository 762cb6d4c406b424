"""Replay a percept recording (edge_client/recording.py) as a live source.

Capture times are shifted so the first recorded frame is captured "now" (or at `t0`), keeping the recorded
spacing; the backend therefore synchronises a replayed sensor with live ones. With `loop=True`
the recording repeats seamlessly (one median frame period between the last frame and the first).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from api.messages import Feedback, PersonPercept
from edge_client.recording import RecordingError, iter_percepts, read_header
from edge_client.sources.base import SourceFrame

_DEFAULT_RATE_HZ = 30.0


class ReplaySource:
    """Frames of a recording, paced at the recorded timing; the payload is the recorded persons."""

    def __init__(
        self,
        path: str | Path,
        realtime: bool = True,
        loop: bool = False,
        t0: float | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.path = Path(path)
        header = read_header(self.path)
        self.recorded_sensor_id = header.sensor_id
        self.intrinsics = header.intrinsics
        self.extrinsics_guess = header.extrinsics_guess
        self._capture_times_s = np.array([p.capture_time_s for p in iter_percepts(self.path)])
        if self._capture_times_s.size == 0:
            raise RecordingError(f"{self.path}: recording has no percepts")
        steps_s = np.diff(self._capture_times_s)
        self._period_s = float(np.median(steps_s)) if steps_s.size and np.median(steps_s) > 0 \
            else 1.0 / _DEFAULT_RATE_HZ
        self.nominal_rate_hz = 1.0 / self._period_s
        self.realtime = realtime
        self.loop = loop
        self.t0 = t0
        self._clock = clock
        self._closed = threading.Event()

    def frames(self) -> Iterator[SourceFrame]:
        first_s = float(self._capture_times_s[0])
        span_s = float(self._capture_times_s[-1]) - first_s + self._period_s
        start_s = self._clock() if self.t0 is None else self.t0
        frame_index = 0
        pass_index = 0
        while not self._closed.is_set():
            for rec in iter_percepts(self.path):
                capture_time_s = start_s + pass_index * span_s + (rec.capture_time_s - first_s)
                if self.realtime:
                    wait_s = capture_time_s - self._clock()
                    if wait_s > 0 and self._closed.wait(wait_s):
                        return
                if self._closed.is_set():
                    return
                yield SourceFrame(
                    frame_index=frame_index,
                    capture_time_s=capture_time_s,
                    payload=rec.persons,
                    source_frame=rec.source_frame,
                    extra={"recorded_frame_index": rec.frame_index,
                           "recorded_capture_time_s": rec.capture_time_s},
                )
                frame_index += 1
            if not self.loop:
                return
            pass_index += 1

    def close(self) -> None:
        self._closed.set()


class RecordedPerception:
    """Pass-through perception for replayed percepts.

    A recording holds finished person percepts, not candidates or heatmaps, so there is nothing
    to fuse feedback with: feedback is ignored and the recorded persons are sent as they were.
    """

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]:
        return list(frame.payload)
