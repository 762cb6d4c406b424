"""Stage 5: semantic feedback — every track predicted to a sensor's next capture and projected into
its image (mean and covariance through the lens model by the unscented transform).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

import numba
import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.joints import N_COCO
from api.messages import Feedback, FeedbackPerson
from server.fusion.unscented import CHOL_JITTER, UT_KAPPA, sigma_points, weighted_moments

# Joints projecting farther than this fraction of the image size outside it are skipped.
OUTSIDE_MARGIN_FRAC: Final = 0.5
# Projected covariances are stored as float16 on the wire (api/messages.py); keep them in range.
MAX_COV_PX2: Final = 6.0e4

# occlusion(sensor_id, xyz_world_m (T, 17, 3)) -> (T, 17) bool: joint's ray blocked by the map.
OcclusionTest = Callable[[str, NDArray[np.float64]], NDArray[np.bool_]]


@dataclass(frozen=True)
class FeedbackBatch:
    """The feedback messages of one frameset by sensor id, and the points they carry as arrays:
    uv_px (S, T, 17, 2) distorted pixels per sensor and track, sent (S, T, 17) joints in a message
    (visible with confidence > 0) — what the echo filter remembers, without re-reading the messages —
    and occluded (S, T, 17), the flags the messages carry (what occluded.py remembers)."""

    messages: dict[str, Feedback]
    uv_px: NDArray[np.float64]
    sent: NDArray[np.bool_]
    occluded: NDArray[np.bool_]


@dataclass(frozen=True)
class ProjectedTracks:
    """Tracks in one sensor's image: uv_px (T, 17, 2), cov_px2 (T, 17, 2, 2), visible (T, 17)."""

    uv_px: NDArray[np.float64]
    cov_px2: NDArray[np.float64]
    visible: NDArray[np.bool_]


def project_batch(
    cameras: Sequence[CameraModel], xyz_world_m: NDArray[np.float64]
) -> NDArray[np.float64]:
    """World points (S, ..., 3), one leading row per camera -> distorted pixels (S, ..., 2).

    Same model as CameraModel.project (radial-tangential), vectorised over cameras; NaN where
    z ≤ 1 cm.
    """
    S = len(cameras)
    shape = xyz_world_m.shape[:-1]
    R = np.stack([c.R_cw for c in cameras])
    t = np.stack([c.t_cw for c in cameras])
    # Intrinsics and distortion as (S, 1) columns against the (S, n) flattened points.
    Kc = np.stack([c.K for c in cameras]).reshape(S, 9, 1)
    k1, k2, p1, p2, k3 = np.moveaxis(np.stack([c.dist for c in cameras])[:, :5, None], 1, 0)
    # One (n, 3) @ (3, 3) product per camera (a broadcast einsum was 3–4× slower here).
    pc = np.matmul(xyz_world_m.reshape(S, -1, 3), np.swapaxes(R, 1, 2)) + t[:, None, :]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = pc[..., 0] / z, pc[..., 1] / z
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = Kc[:, 0] * xd + Kc[:, 1] * yd + Kc[:, 2]
    v = Kc[:, 4] * yd + Kc[:, 5]
    uv = np.stack([u, v], axis=-1)
    return np.where((z > 0.01)[..., None], uv, np.nan).reshape(*shape, 2)


def project_unscented_multi(
    cameras: Sequence[CameraModel], xyz_m: NDArray[np.float64], cov_m2: NDArray[np.float64],
    kappa: float = UT_KAPPA,
) -> ProjectedTracks:
    """Project world joints xyz_m (S, T, J, 3) with covariances (S, T, J, 3, 3) into the distorted
    pixels of camera s (S cameras) -> arrays with a leading S axis.

    A joint is visible when it and all its sigma points are in front of the camera and its mean
    lies within OUTSIDE_MARGIN_FRAC of the image size around the image.

    Compiled (`_unscented_kernel`): the same sigma points, projection and moments as
    `project_unscented_numpy`, per joint in one pass (Shelf, 5 cameras, 2–5 tracks: 322 → 25 µs a
    frameset, CPU, same process). A covariance whose Cholesky factor fails (round-off made it
    indefinite) sends the whole batch to the numpy path, whose square root handles it.
    """
    S = len(cameras)
    if xyz_m.size == 0:
        return project_unscented_numpy(cameras, xyz_m, cov_m2, kappa)
    R = np.stack([c.R_cw for c in cameras]).astype(np.float64)
    t = np.stack([c.t_cw for c in cameras]).astype(np.float64)
    K = np.stack([c.K for c in cameras]).astype(np.float64)
    dist = np.ascontiguousarray(np.stack([c.dist for c in cameras])[:, :5], dtype=np.float64)
    size = np.array([(c.width_px, c.height_px) for c in cameras], dtype=np.float64).reshape(S, 2)
    x = np.ascontiguousarray(xyz_m, dtype=np.float64)
    c = np.ascontiguousarray(cov_m2, dtype=np.float64)
    lead = x.shape[:-1]
    uv, cov_px, visible, ok = _unscented_kernel(R, t, K, dist, size, x.reshape(S, -1, 3), c.reshape(S, -1, 3, 3),
                                                float(kappa), OUTSIDE_MARGIN_FRAC)
    if not ok:
        return project_unscented_numpy(cameras, xyz_m, cov_m2, kappa)
    return ProjectedTracks(uv_px=uv.reshape(*lead, 2), cov_px2=cov_px.reshape(*lead, 2, 2),
                           visible=visible.reshape(lead))


@numba.njit("Tuple((float64[:, :, ::1], float64[:, :, :, ::1], boolean[:, ::1], boolean))(float64[:, :, ::1], "
            "float64[:, ::1], float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, :, ::1], "
            "float64[:, :, :, ::1], float64, float64)", cache=True)
def _unscented_kernel(
    R: NDArray[np.float64], t: NDArray[np.float64], K: NDArray[np.float64], dist: NDArray[np.float64],
    size: NDArray[np.float64], xyz: NDArray[np.float64], cov: NDArray[np.float64], kappa: float,
    margin_frac: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], bool]:
    """Per camera s (R_cw (S, 3, 3), t_cw (S, 3), K (S, 3, 3), dist (S, 5), size (S, 2) px) and its
    points xyz (S, M, 3) / cov (S, M, 3, 3): uv (S, M, 2), cov (S, M, 2, 2), visible (S, M), and
    False when a Cholesky factor failed (outputs then incomplete)."""
    S, M = xyz.shape[0], xyz.shape[1]
    uv = np.zeros((S, M, 2))
    cov_px = np.zeros((S, M, 2, 2))
    visible = np.zeros((S, M), dtype=np.bool_)
    n = 3
    scale = n + kappa
    w0, wi = kappa / scale, 0.5 / scale
    A = np.empty((3, 3))
    L = np.zeros((3, 3))
    pts = np.empty((7, 3))
    uvs = np.empty((7, 2))
    for s in range(S):
        k1, k2, p1, p2, k3 = dist[s, 0], dist[s, 1], dist[s, 2], dist[s, 3], dist[s, 4]
        mx, my = margin_frac * size[s, 0], margin_frac * size[s, 1]
        for m in range(M):
            finite = True
            for i in range(3):
                if not np.isfinite(xyz[s, m, i]):
                    finite = False
                for j in range(3):
                    if not np.isfinite(cov[s, m, i, j]):
                        finite = False
            for i in range(3):
                for j in range(3):
                    cij = cov[s, m, i, j] if finite else (1e-6 if i == j else 0.0)
                    cji = cov[s, m, j, i] if finite else (1e-6 if i == j else 0.0)
                    A[i, j] = 0.5 * (scale * cij + scale * cji) + (CHOL_JITTER if i == j else 0.0)
            # Cholesky A = L Lᵀ (lower), as LAPACK's unblocked potrf.
            for j in range(3):
                d = A[j, j]
                for k in range(j):
                    d -= L[j, k] * L[j, k]
                if not d > 0.0:
                    return uv, cov_px, visible, False
                L[j, j] = np.sqrt(d)
                for i in range(j + 1, 3):
                    e = A[i, j]
                    for k in range(j):
                        e -= L[i, k] * L[j, k]
                    L[i, j] = e / L[j, j]
            for i in range(3):
                mean_i = xyz[s, m, i] if finite else 0.0
                pts[0, i] = mean_i
                for c in range(3):
                    pts[1 + c, i] = mean_i + L[i, c]
                    pts[4 + c, i] = mean_i - L[i, c]
            in_front = True
            for q in range(7):
                pc0 = R[s, 0, 0] * pts[q, 0] + R[s, 0, 1] * pts[q, 1] + R[s, 0, 2] * pts[q, 2] + t[s, 0]
                pc1 = R[s, 1, 0] * pts[q, 0] + R[s, 1, 1] * pts[q, 1] + R[s, 1, 2] * pts[q, 2] + t[s, 1]
                z = R[s, 2, 0] * pts[q, 0] + R[s, 2, 1] * pts[q, 1] + R[s, 2, 2] * pts[q, 2] + t[s, 2]
                if not z > 0.01:
                    in_front = False
                    uvs[q, 0] = uvs[q, 1] = 0.0  # behind the camera: left out (as nan_to_num does)
                    continue
                x, y = pc0 / z, pc1 / z
                r2 = x * x + y * y
                radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
                xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
                yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
                uvs[q, 0] = K[s, 0, 0] * xd + K[s, 0, 1] * yd + K[s, 0, 2]
                uvs[q, 1] = K[s, 1, 1] * yd + K[s, 1, 2]
            for i in range(2):
                acc = w0 * uvs[0, i]
                for q in range(1, 7):
                    acc += wi * uvs[q, i]
                uv[s, m, i] = acc
            for i in range(2):
                for j in range(2):
                    acc = 0.0
                    for q in range(7):
                        acc += (uvs[q, i] - uv[s, m, i]) * (w0 if q == 0 else wi) * (uvs[q, j] - uv[s, m, j])
                    cov_px[s, m, i, j] = acc
            u, v = uv[s, m, 0], uv[s, m, 1]
            inside = (u > -mx) and (u < size[s, 0] - 1 + mx) and (v > -my) and (v < size[s, 1] - 1 + my)
            visible[s, m] = finite and in_front and inside
    return uv, cov_px, visible, True


def project_unscented_numpy(
    cameras: Sequence[CameraModel], xyz_m: NDArray[np.float64], cov_m2: NDArray[np.float64],
    kappa: float = UT_KAPPA,
) -> ProjectedTracks:
    """`project_unscented_multi` as batched numpy: sigma points (unscented.py), `project_batch`,
    weighted moments. The reference of the compiled kernel and its fallback."""
    finite = np.isfinite(xyz_m[..., 0]) & np.all(np.isfinite(cov_m2), axis=(-1, -2))
    mean = np.where(finite[..., None], xyz_m, 0.0)
    cov = np.where(finite[..., None, None], cov_m2, np.eye(3) * 1e-6)
    pts, w = sigma_points(mean, cov, kappa)  # (S, T, J, 7, 3)
    uv_s = project_batch(cameras, pts)  # NaN behind the camera
    in_front = np.all(np.isfinite(uv_s[..., 0]), axis=-1)
    uv, cov_px = weighted_moments(np.nan_to_num(uv_s), w)
    W = np.array([c.width_px for c in cameras], dtype=np.float64).reshape(-1, 1, 1)
    H = np.array([c.height_px for c in cameras], dtype=np.float64).reshape(-1, 1, 1)
    mx, my = OUTSIDE_MARGIN_FRAC * W, OUTSIDE_MARGIN_FRAC * H
    inside = (uv[..., 0] > -mx) & (uv[..., 0] < W - 1 + mx) & (uv[..., 1] > -my) & (uv[..., 1] < H - 1 + my)
    return ProjectedTracks(uv_px=uv, cov_px2=cov_px, visible=finite & in_front & inside)


def project_unscented(
    camera: CameraModel, xyz_m: NDArray[np.float64], cov_m2: NDArray[np.float64], kappa: float = UT_KAPPA
) -> ProjectedTracks:
    """One camera: xyz_m (T, J, 3), cov_m2 (T, J, 3, 3) -> uv (T, J, 2), cov (T, J, 2, 2), visible."""
    p = project_unscented_multi([camera], xyz_m[None], cov_m2[None], kappa)
    return ProjectedTracks(p.uv_px[0], p.cov_px2[0], p.visible[0])


def _person_rows(
    uv_px: NDArray[np.float64], cov_px2: NDArray[np.float64], visible: NDArray[np.bool_],
    conf: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Wire arrays for tracks with any leading shape (..., T, 17): boxes (..., T, 4), uv, cov
    (xx, xy, yy) and confidence (invisible joints zeroed), and which tracks have a visible joint."""
    vis = visible
    uv = np.where(vis[..., None], uv_px, 0.0)
    # Scale the whole 2×2 down (not element-wise clipping, which breaks positive definiteness).
    peak = np.maximum(cov_px2[..., 0, 0], cov_px2[..., 1, 1])
    cov = cov_px2 * np.minimum(1.0, MAX_COV_PX2 / np.maximum(peak, 1e-12))[..., None, None]
    cov3 = np.where(vis[..., None], np.stack([cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]], -1), 0.0)
    c = np.where(vis, np.clip(conf, 0.0, 1.0), 0.0)
    lo = np.where(vis[..., None], uv, np.inf).min(axis=-2)
    hi = np.where(vis[..., None], uv, -np.inf).max(axis=-2)
    boxes = np.concatenate([lo, hi], axis=-1)
    return boxes, uv, cov3, c, vis.any(axis=-1)


def feedback_persons(
    track_ids: Sequence[int], proj: ProjectedTracks, conf: NDArray[np.float64], occluded: NDArray[np.bool_]
) -> list[FeedbackPerson]:
    """FeedbackPerson per track with at least one visible joint; invisible joints get zeros.

    proj: one camera's (T, 17, …) arrays; conf: (T, 17) fused confidence; occluded: (T, 17).
    """
    boxes, uv, cov, c, any_vis = _person_rows(proj.uv_px, proj.cov_px2, proj.visible, conf)
    # model_construct: every field is built here from finite, range-checked arrays (row views).
    return [FeedbackPerson.model_construct(track_id=int(track_ids[t]), box_px=boxes[t], uv_px=uv[t],
                                           cov_px2=cov[t], confidence=c[t], occluded=occluded[t])
            for t in np.flatnonzero(any_vis)]


def build_feedback_batch(
    sensor_ids: Sequence[str], cameras: Sequence[CameraModel], track_ids: Sequence[int],
    xyz_m: NDArray[np.float64], cov_m2: NDArray[np.float64], conf: NDArray[np.float64], *,
    frameset_id: int, capture_time_s: Sequence[float], source_capture_time_s: Sequence[float], now_s: float,
    occlusion: OcclusionTest | None = None,
) -> FeedbackBatch:
    """Feedback for S sensors from tracks predicted to each sensor's `capture_time_s`.

    xyz_m: (S, T, 17, 3), cov_m2: (S, T, 17, 3, 3) COCO joints of the T tracks as predicted for each
    sensor; conf: (T, 17). The wire arrays of all sensors are built in one vectorised pass; each
    message person holds row views of them (no per-element Python lists).
    """
    T = len(track_ids)
    S = len(sensor_ids)
    persons: list[list[FeedbackPerson]] = [[] for _ in range(S)]
    uv_px, sent = np.zeros((S, T, N_COCO, 2)), np.zeros((S, T, N_COCO), bool)
    occ = np.zeros((S, T, N_COCO), bool)
    if T:
        proj = project_unscented_multi(cameras, xyz_m, cov_m2)
        uv_px, sent = proj.uv_px, proj.visible & (conf > 0)
        if occlusion is not None:
            occ = np.stack([occlusion(sid, xyz_m[s]) for s, sid in enumerate(sensor_ids)])
        boxes, uv, cov, c, any_vis = _person_rows(proj.uv_px, proj.cov_px2, proj.visible,
                                                  np.broadcast_to(conf, (S, T, N_COCO)))
        ids = [int(i) for i in track_ids]
        for s, t in zip(*np.nonzero(any_vis), strict=True):
            # model_construct: every field is built here from finite, range-checked arrays.
            persons[s].append(FeedbackPerson.model_construct(
                track_id=ids[t], box_px=boxes[s, t], uv_px=uv[s, t], cov_px2=cov[s, t],
                confidence=c[s, t], occluded=occ[s, t]))
    messages = {sid: Feedback.model_construct(
                frameset_id=int(frameset_id), capture_time_s=float(capture_time_s[s]),
                source_capture_time_s=float(source_capture_time_s[s]), server_time_s=float(now_s),
                persons=persons[s])
            for s, sid in enumerate(sensor_ids)}
    return FeedbackBatch(messages, uv_px, sent, occ)


def build_feedback(
    sensor_id: str, camera: CameraModel, track_ids: Sequence[int], xyz_m: NDArray[np.float64],
    cov_m2: NDArray[np.float64], conf: NDArray[np.float64], *, frameset_id: int, capture_time_s: float,
    source_capture_time_s: float, now_s: float, occlusion: OcclusionTest | None = None,
) -> Feedback:
    """Feedback for one sensor from tracks already predicted to `capture_time_s`.

    xyz_m: (T, 17, 3), cov_m2: (T, 17, 3, 3), conf: (T, 17) COCO joints of the tracks.
    """
    return build_feedback_batch(
        [sensor_id], [camera], track_ids, xyz_m[None], cov_m2[None], conf, frameset_id=frameset_id,
        capture_time_s=[capture_time_s], source_capture_time_s=[source_capture_time_s], now_s=now_s,
        occlusion=occlusion).messages[sensor_id]
