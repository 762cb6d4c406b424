"""Stage 0c: joints the map said were hidden from a view are left out of that view next frameset.

The feedback sent to a sensor flags, per track and joint, a ray camera → joint blocked by the
semantic map (feedback.py, the mapping's occlusion test). A 2D joint the sensor then reports at
that place is not an observation of the person's joint (at best a guess, at worst the occluder's
edge): in the next frameset it is dropped from that view's association and triangulation, while
the other views still triangulate the joint.

Which detection is which track: each of a view's detections is matched to the tracks of the
feedback last sent to that sensor (their predicted pixels for its next capture) by the mean
distance of the joints both have, relative to the feedback box's diagonal, with the Hungarian
method; a detection farther than `gate` from every track is left alone. Only joints of the matched
track flagged occluded are dropped, so another person standing in front is never affected.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from server.fusion.detections import Detections

# Flags are for the sensor's next capture (the feedback is predicted to it); one older than this
# no longer describes where the person is relative to the occluders. 0.25 s ≈ 7 frames at 30 Hz.
OCCLUDED_MAX_AGE_S: Final = 0.25
# Mean joint distance between a detection and a track's predicted joints, as a fraction of the
# track's feedback box diagonal, above which they are not the same person.
MATCH_GATE_BOX_FRAC: Final = 0.25
# Joints a detection and a track must share (valid in both) for the distance to mean anything.
MATCH_MIN_JOINTS: Final = 3


@dataclass(frozen=True)
class SentOcclusion:
    """What the last feedback to one sensor flagged: capture_time_s it was predicted to, uv_px
    (T, 17, 2) predicted pixels, sent (T, 17) joints in the message, occluded (T, 17)."""

    capture_time_s: float
    uv_px: NDArray[np.float64]
    sent: NDArray[np.bool_]
    occluded: NDArray[np.bool_]


def match_to_tracks(
    uv_det_px: NDArray[np.float64], valid_det: NDArray[np.bool_], uv_trk_px: NDArray[np.float64],
    valid_trk: NDArray[np.bool_], gate: float = MATCH_GATE_BOX_FRAC, min_joints: int = MATCH_MIN_JOINTS,
) -> NDArray[np.int64]:
    """One view's N detections (N, 17, 2) / (N, 17) against T tracks' predicted pixels (T, 17, 2) /
    (T, 17) -> (N,) track index per detection, −1 = none (Hungarian on the gated cost)."""
    N, T = uv_det_px.shape[0], uv_trk_px.shape[0]
    out = np.full(N, -1, dtype=np.int64)
    if N == 0 or T == 0:
        return out
    both = valid_det[:, None, :] & valid_trk[None, :, :]  # (N, T, 17)
    d = np.linalg.norm(np.nan_to_num(uv_det_px[:, None] - uv_trk_px[None]), axis=-1)
    n_both = both.sum(axis=-1)
    mean_d = np.where(both, d, 0.0).sum(axis=-1) / np.maximum(n_both, 1)
    lo = np.where(valid_trk[..., None], uv_trk_px, np.inf).min(axis=1)
    hi = np.where(valid_trk[..., None], uv_trk_px, -np.inf).max(axis=1)
    diag = np.linalg.norm(np.nan_to_num(hi - lo, posinf=0.0, neginf=0.0), axis=-1)  # (T,)
    cost = mean_d / np.maximum(diag, 1.0)[None, :]
    ok = (n_both >= min_joints) & (cost <= gate)
    if not ok.any():
        return out
    rows, cols = linear_sum_assignment(np.where(ok, cost, 1e6))
    good = ok[rows, cols]
    out[rows[good]] = cols[good]
    return out


@dataclass
class OccludedJoints:
    """Per sensor, the occlusion flags of the last feedback sent; `drop` applies them to the next
    frameset's detections of that sensor."""

    min_conf: float = 0.3
    max_age_s: float = OCCLUDED_MAX_AGE_S
    gate: float = MATCH_GATE_BOX_FRAC
    _last: dict[str, SentOcclusion] = field(default_factory=dict)

    def record(
        self, sensor_ids: Sequence[str], capture_time_s: NDArray[np.float64], uv_px: NDArray[np.float64],
        sent: NDArray[np.bool_], occluded: NDArray[np.bool_],
    ) -> None:
        """Feedback just sent to S sensors: capture_time_s (S,), uv_px (S, T, 17, 2), sent and
        occluded (S, T, 17). Sensors without any occluded joint are forgotten (nothing to drop)."""
        for s, sid in enumerate(sensor_ids):
            occ = occluded[s] & sent[s]
            if occ.any():
                self._last[sid] = SentOcclusion(float(capture_time_s[s]), uv_px[s], sent[s], occ)
            else:
                self._last.pop(sid, None)

    def mask(self, det: Detections) -> NDArray[np.bool_]:
        """(N, 17) True where a detection's joint belongs to a track flagged occluded in its view."""
        out = np.zeros(det.conf.shape, dtype=bool)
        if not self._last or det.n == 0:
            return out
        for v, sid in enumerate(det.sensor_ids):
            last = self._last.get(sid)
            if last is None or abs(float(det.capture_time_s[v]) - last.capture_time_s) > self.max_age_s:
                continue
            rows = np.flatnonzero(det.view == v)
            if rows.size == 0:
                continue
            track = match_to_tracks(det.uv_px[rows], det.conf[rows] >= self.min_conf, last.uv_px, last.sent,
                                    self.gate)
            hit = track >= 0
            out[rows[hit]] = last.occluded[track[hit]]
        return out

    def drop(self, det: Detections) -> Detections:
        """The detections with occluded joints' confidence set to 0 (unused downstream)."""
        m = self.mask(det)
        return replace(det, conf=np.where(m, 0.0, det.conf)) if np.any(m) else det
