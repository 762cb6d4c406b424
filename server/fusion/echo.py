"""Stage 0b: recognise 2D joints that are the backend's own feedback coming back (echo).

A sensor that recovers a joint it did not detect (or adds a person it did not see) reports the
feedback point itself — the backend's prediction, not a measurement. Triangulating it closes a loop
with gain one on the track's own state: prediction errors are re-measured as truth and accumulate.
Measured on `bench sim` (16 cameras, 6 persons, 100 frames; sensors recovering joints): MPJPE
37.4 mm with echoes triangulated (median creeping 25.6 → 27.3 mm over the run), 41.1 mm with the
sensors' added persons too, 34.7 mm with echoes ignored (35.2 mm without feedback).

Feedback travels as float32 pixels both ways (api/messages.py), so an echoed joint equals a sent
feedback point to float32 precision; a detection landing within ECHO_TOL_PX of a prediction by
chance is negligible. Feedback of the last `horizon_s` (the sensors' feedback max age) is kept,
since a sensor may use an older message than the newest one.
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

ECHO_TOL_PX: Final = 1e-2
# Reference parameters, "feedback max age" 1.0 s: a sensor ignores older feedback.
ECHO_HORIZON_S: Final = 1.0


def echo_mask(
    uv_px: NDArray[np.float64], sent_uv_px: NDArray[np.float64], tol_px: float = ECHO_TOL_PX
) -> NDArray[np.bool_]:
    """Joints of N detections (N, 17, 2) equal to the same joint of any of M sent feedback persons
    (M, 17, 2) -> (N, 17) bool. Both are rounded to float32 first (the wire precision)."""
    if sent_uv_px.shape[0] == 0 or uv_px.shape[0] == 0:
        return np.zeros(uv_px.shape[:2], dtype=bool)
    a = uv_px.astype(np.float32).astype(np.float64)
    b = sent_uv_px.astype(np.float32).astype(np.float64)
    d = np.abs(a[:, None] - b[None]).max(axis=-1)  # (N, M, 17)
    return np.any(d <= tol_px, axis=1)


@dataclass
class EchoFilter:
    """The feedback points recently sent to each sensor, and the mask of detections echoing them."""

    horizon_s: float = ECHO_HORIZON_S
    tol_px: float = ECHO_TOL_PX
    _sent: dict[str, deque[tuple[float, NDArray[np.float64]]]] = field(default_factory=dict)

    def record(self, feedback: Mapping[str, Feedback]) -> None:
        """Remember the points of each sensor's feedback (uv of joints with confidence > 0)."""
        for sid, fb in feedback.items():
            if not fb.persons:
                continue
            uv = np.array([p.uv_px for p in fb.persons], dtype=np.float64).reshape(-1, N_COCO, 2)
            conf = np.array([p.confidence for p in fb.persons], dtype=np.float64).reshape(-1, N_COCO)
            # A joint not sent (confidence 0, uv 0) must not match a detection at the origin.
            uv = np.where(conf[..., None] > 0, uv, np.nan)
            q = self._sent.setdefault(sid, deque())
            q.append((fb.capture_time_s, uv))
            while q and q[0][0] < fb.capture_time_s - self.horizon_s:
                q.popleft()

    def mask(self, det: Detections) -> NDArray[np.bool_]:
        """(N, 17) True where a detection's joint is a feedback point sent to its sensor."""
        out = np.zeros(det.conf.shape, dtype=bool)
        for v, sid in enumerate(det.sensor_ids):
            q = self._sent.get(sid)
            rows = det.view == v
            if not q or not np.any(rows):
                continue
            sent = np.concatenate([uv for _, uv in q], axis=0)
            out[rows] = echo_mask(det.uv_px[rows], sent, self.tol_px)
        return out

    def drop(self, det: Detections) -> Detections:
        """The detections with echoed joints' confidence set to 0 (unused downstream)."""
        m = self.mask(det)
        return replace(det, conf=np.where(m, 0.0, det.conf)) if np.any(m) else det
