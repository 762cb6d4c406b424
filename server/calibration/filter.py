"""Stage 1: keep the framesets and persons calibration can trust (reference parameters,
"Calibration / frameset filter"), as undistorted normalised keypoints.

A frameset passes when its views' capture times span ≤ `max_span_s` with std ≤ `max_std_s`.
Per person: joints under `min_confidence` are dropped, both hips and both shoulders must remain,
persons whose boxes come within `crowd_gap_px` of another box of the same camera are dropped
(their keypoints are the likeliest to be mixed up), and a camera with more than
`max_persons_per_camera` persons is skipped.

The solves take the contract's COCO-17 joints. Tried and left out: OpenPose's other BODY25 joints as
well (its own neck and mid-hip, the six foot points), carried through to the solves and not scored.
Shelf, seed 0 (without them: 2-fold CV inside 300–450 2.38 / 3.44 px, held-out 451–600 3.96): all
eight 2.49 / 3.53 / 4.04, the feet 2.42 / 3.37 / 4.00, neck and mid-hip 2.40 / 11.9 (a runaway) / 4.00.
The feet's CV is split between the folds (mean 2.90 against 2.91) and held-out worse; carrying them would
also take the contract beyond COCO-17.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.joints import J
from server.calibration.config import CalibrationSettings
from server.fusion.detections import stack_detections
from server.fusion.types import Frameset

TORSO: Final = np.array([J["l_shoulder"], J["r_shoulder"], J["l_hip"], J["r_hip"]])


@dataclass(frozen=True)
class CalibrationDetections:
    """The persons of one filtered frameset, N rows.

    time_s: reference capture time of the frameset, s; camera: (N,) index into the run's camera
    order; xn: (N, 17, 2) undistorted normalised keypoints; conf: (N, 17), 0 = not usable;
    cov_n: (N, 17, 2, 2) keypoint covariance in normalised coordinates; track_id: (N,) the sensor's
    local track id (−1 = none; the simulator's person id in the bench, to measure association).
    """

    time_s: float
    camera: NDArray[np.int64]
    xn: NDArray[np.float64]
    conf: NDArray[np.float64]
    cov_n: NDArray[np.float64]
    track_id: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.camera.shape[0])

    def content_key(self) -> bytes:
        """A digest of the persons (cameras, keypoints, confidences, covariances), not of the time or the
        track ids: equal for a frameset whose detections repeat another's exactly (a replay, a sensor
        resending a frame)."""
        digest = hashlib.blake2b(digest_size=16)
        for a in (self.camera, self.xn, self.conf, self.cov_n):
            digest.update(np.ascontiguousarray(a).tobytes())
        return digest.digest()


def times_consistent(capture_time_s: NDArray[np.float64], max_span_s: float, max_std_s: float) -> bool:
    """Capture times (V,) of one frameset within the span and spread bounds."""
    if capture_time_s.size == 0:
        return False
    return bool(np.ptp(capture_time_s) <= max_span_s and np.std(capture_time_s) <= max_std_s)


def crowded(box_px: NDArray[np.float64], view: NDArray[np.int64], gap_px: float) -> NDArray[np.bool_]:
    """(N,) persons whose box (N, 4) x0 y0 x1 y1 comes within gap_px of another box in the same view."""
    dx = np.maximum(0.0, np.maximum(box_px[:, None, 0] - box_px[None, :, 2], box_px[None, :, 0] - box_px[:, None, 2]))
    dy = np.maximum(0.0, np.maximum(box_px[:, None, 1] - box_px[None, :, 3], box_px[None, :, 1] - box_px[:, None, 3]))
    close = np.hypot(dx, dy) < gap_px
    same = view[:, None] == view[None, :]
    np.fill_diagonal(same, False)
    return np.any(close & same, axis=1)


def filter_frameset(
    frameset: Frameset, cameras: Mapping[str, CameraModel], camera_index: Mapping[str, int],
    settings: CalibrationSettings,
) -> CalibrationDetections | None:
    """The usable persons of `frameset` (None when the frameset fails the time bounds or none is left).

    cameras: the run's camera models (intrinsics are what matters: keypoints are undistorted with
    them); camera_index: the run's index of each sensor id.
    """
    known = {sid: cameras[sid] for sid in frameset.views if sid in camera_index}
    det = stack_detections(frameset, known)
    if not times_consistent(det.capture_time_s, settings.max_span_s, settings.max_std_s) or det.n == 0:
        return None
    boxes = np.array([p.box_px for sid in det.sensor_ids for p in frameset.views[sid].percepts.persons],
                     dtype=np.float64).reshape(-1, 4)
    track = np.array([p.local_track_id for sid in det.sensor_ids for p in frameset.views[sid].percepts.persons],
                     dtype=np.int64)
    # Tried and left out: a separate threshold for the joints outside the torso (Shelf, seed 0, torso at 0.5;
    # one threshold of 0.5: 2-fold CV inside 300–450 2.38 / 3.44 px, held-out 451–600 3.960): 0.3 2.37 /
    # 4.36 / 3.959, 0.7 2.40 / 3.49 / 3.956.
    conf = np.where(det.conf >= settings.min_confidence, det.conf, 0.0)
    # Tried and left out: persons failing only this test (≥ 6 joints) or left alone by the association,
    # attached in the solves' re-association to the hypothesis whose joints they reproject within 12 px of
    # (median). On Shelf 300–450 it gives camera 4 the third actor it sees torso-occluded at x ≈ 415 px
    # (60 views; its hypotheses otherwise cover 530–730 px only), yet held-out 451–600 went 3.96 -> 3.98 px
    # (seed 0; seed 2: 3.95 -> 3.99; a 30 px gate, seed 0: 3.99) and camera 4 itself 5.46 -> 5.52 (official
    # 4.89): occluded persons' OpenPose keypoints fit the rig worse than they widen its view.
    keep = np.all(conf[:, TORSO] > 0, axis=1)
    keep &= ~crowded(boxes, det.view, settings.crowd_gap_px)
    per_view = np.bincount(det.view, minlength=len(det.sensor_ids))
    keep &= per_view[det.view] <= settings.max_persons_per_camera
    if not np.any(keep):
        return None
    cam_of_view = np.array([camera_index[s] for s in det.sensor_ids], dtype=np.int64)
    return CalibrationDetections(
        time_s=frameset.capture_time_s, camera=cam_of_view[det.view[keep]], xn=det.xn[keep],
        conf=conf[keep], cov_n=det.cov_n[keep], track_id=track[keep],
    )
