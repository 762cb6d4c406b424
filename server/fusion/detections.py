"""Stage 0: the persons of one frameset as stacked numpy arrays in normalised camera coordinates.

Every later stage works on these arrays; nothing downstream touches pydantic messages.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.joints import N_COCO
from server.fusion.types import Frameset

# A keypoint with zero (or tiny) covariance would be treated as exact; the smallest spread a
# heatmap peak can resolve is about a pixel, so every 2×2 covariance gets this on its diagonal.
MIN_KEYPOINT_VAR_PX2: Final = 1.0

# Half step of the central difference used for the Jacobian of undistortion (pixels).
_UNDISTORT_STEP_PX: Final = 0.5


@dataclass(frozen=True)
class Detections:
    """All person detections of one frameset, stacked over (view, person) into N rows.

    V views (sorted by sensor id), N detections in total:
    - sensor_ids: (V,), cameras: (V,), capture_time_s: (V,) sensor clock, s
    - view: (N,) view index of each detection
    - uv_px: (N, 17, 2) distorted pixels; xn: (N, 17, 2) undistorted normalised coordinates
    - conf: (N, 17) keypoint confidence in [0, 1]
    - cov_n: (N, 17, 2, 2) keypoint covariance in normalised coordinates (floored)
    - depth_m, depth_sigma_m: (N, 17) depth along +Z and its σ, m; 0 = none
    - P: (V, 3, 4) world → normalised projection matrices
    """

    sensor_ids: tuple[str, ...]
    cameras: tuple[CameraModel, ...]
    capture_time_s: NDArray[np.float64]
    view: NDArray[np.int64]
    uv_px: NDArray[np.float64]
    xn: NDArray[np.float64]
    conf: NDArray[np.float64]
    cov_n: NDArray[np.float64]
    depth_m: NDArray[np.float64]
    depth_sigma_m: NDArray[np.float64]
    P: NDArray[np.float64]

    @property
    def n(self) -> int:
        return int(self.view.shape[0])


def undistort_jacobian(camera: CameraModel, uv_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """d(normalised)/d(pixel) at pixels (..., 2) -> (..., 2, 2)."""
    if not camera.has_distortion:
        Kinv = np.linalg.inv(camera.K)[:2, :2]
        return np.broadcast_to(Kinv, (*uv_px.shape[:-1], 2, 2)).copy()
    h = _UNDISTORT_STEP_PX
    offsets = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
    xn = camera.undistort_to_normalised(uv_px[..., None, :] + offsets)  # (..., 4, 2)
    d_du = (xn[..., 0, :] - xn[..., 1, :]) / (2 * h)
    d_dv = (xn[..., 2, :] - xn[..., 3, :]) / (2 * h)
    return np.stack([d_du, d_dv], axis=-1)


def stack_detections(frameset: Frameset, cameras: Mapping[str, CameraModel]) -> Detections:
    """Stack the persons of every view that has a camera model (views without one are skipped)."""
    sensor_ids = tuple(sorted(s for s in frameset.views if s in cameras))
    cams = tuple(cameras[s] for s in sensor_ids)
    view_rows: list[NDArray[np.int64]] = []
    uv_l, xn_l, conf_l, cov_l, dep_l, dsig_l = [], [], [], [], [], []
    for v, sid in enumerate(sensor_ids):
        persons = frameset.views[sid].percepts.persons
        if not persons:
            continue
        cam = cams[v]
        uv = np.array([p.uv_px for p in persons], dtype=np.float64)
        c = np.array([p.cov_px2 for p in persons], dtype=np.float64)
        cov_px = np.empty((*c.shape[:2], 2, 2))
        cov_px[..., 0, 0] = c[..., 0] + MIN_KEYPOINT_VAR_PX2
        cov_px[..., 0, 1] = cov_px[..., 1, 0] = c[..., 1]
        cov_px[..., 1, 1] = c[..., 2] + MIN_KEYPOINT_VAR_PX2
        Jac = undistort_jacobian(cam, uv)
        zeros = np.zeros((len(persons), N_COCO))
        view_rows.append(np.full(len(persons), v, dtype=np.int64))
        uv_l.append(uv)
        xn_l.append(cam.undistort_to_normalised(uv))
        conf_l.append(np.array([p.confidence for p in persons], dtype=np.float64))
        cov_l.append(Jac @ cov_px @ np.swapaxes(Jac, -1, -2))
        dep_l.append(np.array([p.depth_m if p.depth_m is not None else zeros[0] for p in persons],
                              dtype=np.float64))
        dsig_l.append(np.array([p.depth_sigma_m if p.depth_sigma_m is not None else zeros[0]
                                for p in persons], dtype=np.float64))
    P = (np.stack([c.P_norm for c in cams]) if cams else np.zeros((0, 3, 4)))
    times = np.array([frameset.views[s].percepts.capture_time_s for s in sensor_ids], dtype=np.float64)
    if not view_rows:
        e2 = np.zeros((0, N_COCO, 2))
        e1 = np.zeros((0, N_COCO))
        return Detections(sensor_ids, cams, times, np.zeros(0, dtype=np.int64), e2, e2.copy(), e1,
                          np.zeros((0, N_COCO, 2, 2)), e1.copy(), e1.copy(), P)
    return Detections(
        sensor_ids=sensor_ids, cameras=cams, capture_time_s=times,
        view=np.concatenate(view_rows), uv_px=np.concatenate(uv_l), xn=np.concatenate(xn_l),
        conf=np.concatenate(conf_l), cov_n=np.concatenate(cov_l), depth_m=np.concatenate(dep_l),
        depth_sigma_m=np.concatenate(dsig_l), P=P,
    )
