"""Stage 5: semantic feedback — every track predicted to a sensor's next capture and projected into
its image (mean and covariance through the lens model by the unscented transform).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.joints import N_COCO
from api.messages import Feedback, FeedbackPerson
from server.fusion.unscented import UT_KAPPA, sigma_points, weighted_moments

# Joints projecting farther than this fraction of the image size outside it are skipped.
OUTSIDE_MARGIN_FRAC: Final = 0.5
# Projected covariances are stored as float16 on the wire (api/messages.py); keep them in range.
MAX_COV_PX2: Final = 6.0e4

# occlusion(sensor_id, xyz_world_m (T, 17, 3)) -> (T, 17) bool: joint's ray blocked by the map.
OcclusionTest = Callable[[str, NDArray[np.float64]], NDArray[np.bool_]]


@dataclass(frozen=True)
class ProjectedTracks:
    """Tracks in one sensor's image: uv_px (T, 17, 2), cov_px2 (T, 17, 2, 2), visible (T, 17)."""

    uv_px: NDArray[np.float64]
    cov_px2: NDArray[np.float64]
    visible: NDArray[np.bool_]


def project_unscented(
    camera: CameraModel, xyz_m: NDArray[np.float64], cov_m2: NDArray[np.float64], kappa: float = UT_KAPPA
) -> ProjectedTracks:
    """Project world joints xyz_m (T, J, 3) with covariances (T, J, 3, 3) into distorted pixels.

    A joint is visible when it and all its sigma points are in front of the camera and its mean
    lies within OUTSIDE_MARGIN_FRAC of the image size around the image.
    """
    finite = np.isfinite(xyz_m[..., 0]) & np.all(np.isfinite(cov_m2), axis=(-1, -2))
    mean = np.where(finite[..., None], xyz_m, 0.0)
    cov = np.where(finite[..., None, None], cov_m2, np.eye(3) * 1e-6)
    pts, w = sigma_points(mean, cov, kappa)  # (T, J, 7, 3)
    uv_s = camera.project(pts)  # NaN behind the camera
    in_front = np.all(np.isfinite(uv_s[..., 0]), axis=-1)
    uv, cov_px = weighted_moments(np.nan_to_num(uv_s), w)
    W, H = camera.width_px, camera.height_px
    mx, my = OUTSIDE_MARGIN_FRAC * W, OUTSIDE_MARGIN_FRAC * H
    inside = (uv[..., 0] > -mx) & (uv[..., 0] < W - 1 + mx) & (uv[..., 1] > -my) & (uv[..., 1] < H - 1 + my)
    return ProjectedTracks(uv_px=uv, cov_px2=cov_px, visible=finite & in_front & inside)


def feedback_persons(
    track_ids: list[int], proj: ProjectedTracks, conf: NDArray[np.float64], occluded: NDArray[np.bool_]
) -> list[FeedbackPerson]:
    """FeedbackPerson per track with at least one visible joint; invisible joints get zeros.

    conf: (T, 17) fused confidence; occluded: (T, 17).
    """
    out: list[FeedbackPerson] = []
    vis = proj.visible
    uv = np.where(vis[..., None], proj.uv_px, 0.0)
    cov = np.clip(proj.cov_px2, -MAX_COV_PX2, MAX_COV_PX2)
    cov3 = np.where(vis[..., None], np.stack([cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]], -1), 0.0)
    c = np.where(vis, np.clip(conf, 0.0, 1.0), 0.0)
    for t, tid in enumerate(track_ids):
        if not np.any(vis[t]):
            continue
        u = uv[t, vis[t]]
        box = [float(u[:, 0].min()), float(u[:, 1].min()), float(u[:, 0].max()), float(u[:, 1].max())]
        # model_construct: every field is built here from finite, range-checked arrays.
        out.append(FeedbackPerson.model_construct(
            track_id=int(tid), box_px=box, uv_px=uv[t].tolist(), cov_px2=cov3[t].tolist(),
            confidence=c[t].tolist(), occluded=[bool(o) for o in occluded[t]]))
    return out


def build_feedback(
    sensor_id: str, camera: CameraModel, track_ids: list[int], xyz_m: NDArray[np.float64],
    cov_m2: NDArray[np.float64], conf: NDArray[np.float64], *, frameset_id: int, capture_time_s: float,
    source_capture_time_s: float, now_s: float, occlusion: OcclusionTest | None = None,
) -> Feedback:
    """Feedback for one sensor from tracks already predicted to `capture_time_s`.

    xyz_m: (T, 17, 3), cov_m2: (T, 17, 3, 3), conf: (T, 17) COCO joints of the tracks.
    """
    T = len(track_ids)
    proj = project_unscented(camera, xyz_m, cov_m2) if T else ProjectedTracks(
        np.zeros((0, N_COCO, 2)), np.zeros((0, N_COCO, 2, 2)), np.zeros((0, N_COCO), bool))
    occ = occlusion(sensor_id, xyz_m) if (occlusion is not None and T) else np.zeros((T, N_COCO), bool)
    persons = feedback_persons(track_ids, proj, conf, occ)
    return Feedback.model_construct(
        frameset_id=int(frameset_id), capture_time_s=float(capture_time_s),
        source_capture_time_s=float(source_capture_time_s), server_time_s=float(now_s), persons=persons)
