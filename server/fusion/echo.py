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

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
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

    Per sensor a multiset of point keys (key → how many kept messages hold it) and the messages'
    keys in time order, so recording and expiring a message cost its own size only (re-sorting a
    second of history every frameset cost 0.9 ms on Shelf).
    """

    horizon_s: float = ECHO_HORIZON_S
    _sent: dict[str, deque[tuple[float, list[int]]]] = field(default_factory=dict)
    _count: dict[str, dict[int, int]] = field(default_factory=dict)

    def record(self, feedback: Mapping[str, Feedback]) -> None:
        """Remember the points of each sensor's feedback (uv of joints with confidence > 0)."""
        for sid, fb in feedback.items():
            q = self._sent.setdefault(sid, deque())
            count = self._count.setdefault(sid, {})
            if fb.persons:
                uv = np.array([p.uv_px for p in fb.persons], dtype=np.float64).reshape(-1, N_COCO, 2)
                conf = np.array([p.confidence for p in fb.persons], dtype=np.float64).reshape(-1, N_COCO)
                # A joint not sent (confidence 0, uv 0) must not match a detection at the origin.
                keys = point_keys(uv)[conf > 0].tolist()
                q.append((fb.capture_time_s, keys))
                for k in keys:
                    count[k] = count.get(k, 0) + 1
            while q and q[0][0] < fb.capture_time_s - self.horizon_s:
                for k in q.popleft()[1]:
                    if (n := count[k]) > 1:
                        count[k] = n - 1
                    else:
                        del count[k]

    def mask(self, det: Detections) -> NDArray[np.bool_]:
        """(N, 17) True where a detection's joint is a feedback point sent to its sensor."""
        out = np.zeros(det.conf.shape, dtype=bool)
        if det.n == 0:
            return out
        keys = point_keys(det.uv_px)
        for v, sid in enumerate(det.sensor_ids):
            count = self._count.get(sid)
            rows = np.flatnonzero(det.view == v)
            if count and rows.size:
                k = keys[rows].ravel().tolist()
                out[rows] = np.fromiter((x in count for x in k), dtype=bool, count=len(k)).reshape(-1, N_COCO)
        return out

    def drop(self, det: Detections) -> Detections:
        """The detections with echoed joints' confidence set to 0 (unused downstream)."""
        m = self.mask(det)
        return replace(det, conf=np.where(m, 0.0, det.conf)) if np.any(m) else det
