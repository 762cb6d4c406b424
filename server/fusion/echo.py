"""Stage 0b: recognise 2D joints that are the backend's own feedback coming back (echo).

A sensor that recovers a joint it did not detect (or adds a person it did not see) reports the
feedback point itself — the backend's prediction, not a measurement. Triangulating it closes a loop
with gain one on the track's own state: prediction errors are re-measured as truth and accumulate.
Measured on `bench sim` (16 cameras, 6 persons, 100 frames; sensors recovering joints): MPJPE
37.4 mm with echoes triangulated (median creeping 25.6 → 27.3 mm over the run), 41.1 mm with the
sensors' added persons too, 34.7 mm with echoes ignored (35.2 mm without feedback).

Feedback travels as float32 pixels both ways (api/messages.py), so an echoed joint equals a sent
feedback point bit for bit at float32 precision (matched by integer keys); a detection equal to a
prediction by chance is negligible. Feedback of the last `horizon_s` (the sensors' feedback max
age) is kept, since a sensor may use an older message than the newest one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from itertools import repeat
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.joints import N_COCO
from api.messages import Feedback
from server.fusion.detections import Detections

# Reference parameters, "feedback max age" 1.0 s: a sensor ignores older feedback.
ECHO_HORIZON_S: Final = 1.0
_JOINT_MIX: Final = 0x9E3779B97F4A7C15  # odd 64-bit constant (golden ratio), spreads joint indices


def point_keys(uv_px: NDArray[np.float64]) -> NDArray[np.uint64]:
    """One integer per joint of (..., 17, 2) pixels: the float32 bit patterns of u and v, mixed with
    the joint index (so joint j matches only joint j)."""
    bits = np.ascontiguousarray(uv_px, dtype=np.float32).view(np.uint32).astype(np.uint64)
    key = (bits[..., 0] << np.uint64(32)) | bits[..., 1]
    joint = np.arange(uv_px.shape[-2], dtype=np.uint64) * np.uint64(_JOINT_MIX)
    return key ^ joint


def sent_keys(sent_uv_px: NDArray[np.float64]) -> NDArray[np.uint64]:
    """Sorted unique keys of the sent feedback joints (M, 17, 2); NaN = joint not sent."""
    return np.unique(point_keys(sent_uv_px)[np.all(np.isfinite(sent_uv_px), axis=-1)])


def echo_mask(uv_px: NDArray[np.float64], sent: NDArray[np.uint64]) -> NDArray[np.bool_]:
    """Joints of N detections (N, 17, 2) equal, at float32 (wire) precision, to the same joint of a
    sent feedback person, given the sorted keys `sent` (`sent_keys`) -> (N, 17) bool."""
    if sent.size == 0 or uv_px.shape[0] == 0:
        return np.zeros(uv_px.shape[:2], dtype=bool)
    k = point_keys(uv_px)
    i = np.minimum(np.searchsorted(sent, k), sent.size - 1)
    return sent[i] == k


@dataclass
class EchoFilter:
    """The feedback points recently sent to each sensor, and the mask of detections echoing them.

    Per sensor a dict point key → the newest capture time it was sent for: a key is an echo while
    that time is within `horizon_s` of the sensor's newest feedback. Recording is one C-level dict
    update per sensor; entries past the horizon are dropped whenever the dict has doubled since the
    last sweep (amortised O(1)). Measured on the 16-camera, 6-person simulation (100 framesets, CPU
    time, one run): 0.35 ms a frameset from the wire arrays, 1.8 ms with the per-message multiset it
    replaces (which had replaced re-sorting a second of history, 0.9 ms on Shelf).
    """

    horizon_s: float = ECHO_HORIZON_S
    _sent: dict[str, dict[int, float]] = field(default_factory=dict)
    _newest_s: dict[str, float] = field(default_factory=dict)
    _sweep_at: dict[str, int] = field(default_factory=dict)

    def record(self, feedback: Mapping[str, Feedback]) -> None:
        """Remember the points of each sensor's feedback (uv of joints with confidence > 0)."""
        for sid, fb in feedback.items():
            uv = np.array([p.uv_px for p in fb.persons], dtype=np.float64).reshape(-1, N_COCO, 2)
            conf = np.array([p.confidence for p in fb.persons], dtype=np.float64).reshape(-1, N_COCO)
            self.record_points([sid], np.array([fb.capture_time_s]), uv[None], (conf > 0)[None])

    def record_points(
        self, sensor_ids: Sequence[str], capture_time_s: NDArray[np.float64], uv_px: NDArray[np.float64],
        sent: NDArray[np.bool_],
    ) -> None:
        """Remember the points sent to S sensors: capture_time_s (S,) of each sensor's feedback,
        uv_px (S, M, 17, 2) wire pixels and sent (S, M, 17) the joints the messages carry.

        A joint not sent (confidence 0, uv 0) must not match a detection at the origin: only `sent`
        joints are kept.
        """
        keys = point_keys(uv_px) if uv_px.size else np.zeros(sent.shape, np.uint64)
        for s, sid in enumerate(sensor_ids):
            t = float(capture_time_s[s])
            last = self._sent.setdefault(sid, {})
            last.update(dict.fromkeys(keys[s][sent[s]].tolist(), t))
            newest = self._newest_s[sid] = max(self._newest_s.get(sid, t), t)
            if len(last) > self._sweep_at.get(sid, 0):
                cutoff = newest - self.horizon_s
                last = self._sent[sid] = {k: ts for k, ts in last.items() if ts >= cutoff}
                self._sweep_at[sid] = 2 * len(last) + 256

    def mask(self, det: Detections) -> NDArray[np.bool_]:
        """(N, 17) True where a detection's joint is a feedback point sent to its sensor."""
        out = np.zeros(det.conf.shape, dtype=bool)
        if det.n == 0:
            return out
        keys = point_keys(det.uv_px)
        for v, sid in enumerate(det.sensor_ids):
            last = self._sent.get(sid)
            rows = np.flatnonzero(det.view == v)
            if last and rows.size:
                cutoff = self._newest_s[sid] - self.horizon_s
                k = keys[rows].ravel().tolist()
                # map(dict.get) runs in C; comparing the times afterwards is one vectorised op.
                sent_s = np.fromiter(map(last.get, k, repeat(-np.inf)), dtype=np.float64, count=len(k))
                out[rows] = (sent_s >= cutoff).reshape(-1, N_COCO)
        return out

    def drop(self, det: Detections) -> Detections:
        """The detections with echoed joints' confidence set to 0 (unused downstream)."""
        m = self.mask(det)
        return replace(det, conf=np.where(m, 0.0, det.conf)) if np.any(m) else det
