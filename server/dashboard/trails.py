"""Short trails: the last few seconds of each track's anchor position, by capture time."""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

DEFAULT_TRAIL_WINDOW_S = 2.0


class TrailHistory:
    """Per-track time-stamped positions inside a sliding window of `window_s` seconds.

    Not thread-safe on its own; the Dashboard calls it under its update lock.
    """

    def __init__(self, window_s: float = DEFAULT_TRAIL_WINDOW_S) -> None:
        if window_s <= 0:
            raise ValueError("window_s must be positive")
        self.window_s = window_s
        self._samples: dict[int, deque[tuple[float, NDArray[np.float64]]]] = {}

    def add(self, track_id: int, time_s: float, xyz_world_m: NDArray[np.float64]) -> None:
        samples = self._samples.setdefault(track_id, deque())
        samples.append((time_s, np.asarray(xyz_world_m, dtype=np.float64).copy()))

    def advance(self, now_s: float) -> None:
        """Drop samples outside [now_s - window_s, now_s]; a clock that jumps back (replay restart)
        drops the samples from the 'future' too. Tracks left empty are forgotten."""
        for track_id in list(self._samples):
            samples = self._samples[track_id]
            kept = [(t, p) for t, p in samples if now_s - self.window_s <= t <= now_s]
            if kept:
                self._samples[track_id] = deque(kept)
            else:
                del self._samples[track_id]

    def forget(self, track_id: int) -> None:
        self._samples.pop(track_id, None)

    def points(self, track_id: int) -> NDArray[np.float64]:
        """Positions of one track, oldest first: shape (M, 3), M ≥ 0."""
        samples = self._samples.get(track_id)
        if not samples:
            return np.zeros((0, 3), dtype=np.float64)
        return np.stack([p for _, p in samples])

    def track_ids(self) -> set[int]:
        return set(self._samples)
