"""Stage 0: the persons of one frameset as stacked numpy arrays in normalised camera coordinates.

Every later stage works on these arrays; nothing downstream touches pydantic messages.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numba
import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.covariance import from_wire as cov_matrix
from api.joints import N_COCO
from server.fusion.types import Frameset

# A keypoint with zero (or tiny) covariance would be treated as exact; the smallest spread a
# heatmap peak can resolve is about a pixel, so every 2×2 covariance gets this on its diagonal.
MIN_KEYPOINT_VAR_PX2: Final = 1.0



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


def undistort_jacobian(
    camera: CameraModel, uv_px: NDArray[np.float64], xn: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """d(normalised)/d(pixel) at pixels uv_px (..., 2) of one camera -> (..., 2, 2)."""
    if xn is None:
        xn = camera.undistort_to_normalised(uv_px)
    lead = xn.shape[:-1]
    return _undistort_jacobian(np.broadcast_to(camera.K, (*lead, 3, 3)),
                               np.broadcast_to(camera.dist[:5], (*lead, 5)), xn)


def _undistort_jacobian(
    K: NDArray[np.float64], dist: NDArray[np.float64], xn: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Inverse of the analytic Jacobian of radial-tangential distortion + K at undistorted points.

    K: (..., 3, 3), dist: (..., 5) per point, xn: (..., 2) -> (..., 2, 2).
    """
    k1, k2, p1, p2, k3 = np.moveaxis(dist, -1, 0)
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r²
    Jd = np.empty((*x.shape, 2, 2))
    Jd[..., 0, 0] = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
    Jd[..., 0, 1] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    Jd[..., 1, 0] = Jd[..., 0, 1]
    Jd[..., 1, 1] = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
    A = K[..., :2, :2] @ Jd
    # Closed-form 2×2 inverse: a few vectorised expressions instead of a batched LAPACK call.
    inv = np.empty_like(A)
    inv[..., 0, 0], inv[..., 1, 1] = A[..., 1, 1], A[..., 0, 0]
    inv[..., 0, 1], inv[..., 1, 0] = -A[..., 0, 1], -A[..., 1, 0]
    return inv / (A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0])[..., None, None]


def _stacked(rows: list[NDArray[np.float64]], shape: tuple[int, ...]) -> NDArray[np.float64]:
    """Per-person arrays (the messages' ArrayField fields) stacked -> array of `shape`."""
    return np.stack(rows).astype(np.float64, copy=False) if rows else np.zeros(shape)


def stack_detections(frameset: Frameset, cameras: Mapping[str, CameraModel]) -> Detections:
    """Stack the persons of every view that has a camera model (views without one are skipped)."""
    sensor_ids = tuple(sorted(s for s in frameset.views if s in cameras))
    cams = tuple(cameras[s] for s in sensor_ids)
    persons = [(v, p) for v, sid in enumerate(sensor_ids) for p in frameset.views[sid].percepts.persons]
    N = len(persons)
    P = np.stack([c.P_norm for c in cams]) if cams else np.zeros((0, 3, 4))
    times = np.array([frameset.views[s].percepts.capture_time_s for s in sensor_ids], dtype=np.float64)
    view = np.array([v for v, _ in persons], dtype=np.int64)
    uv = _stacked([p.uv_px for _, p in persons], (N, N_COCO, 2))
    c = _stacked([p.cov_px2 for _, p in persons], (N, N_COCO, 3))
    conf = _stacked([p.confidence for _, p in persons], (N, N_COCO))
    if any(p.depth_m is not None or p.depth_sigma_m is not None for _, p in persons):
        zero = np.zeros(N_COCO)
        depth = _stacked([p.depth_m if p.depth_m is not None else zero for _, p in persons], (N, N_COCO))
        depth_sigma = _stacked([p.depth_sigma_m if p.depth_sigma_m is not None else zero
                                for _, p in persons], (N, N_COCO))
    else:  # no sensor sent depth (the common case)
        depth, depth_sigma = np.zeros((N, N_COCO)), np.zeros((N, N_COCO))
    xn = np.empty_like(uv)
    for v, cam in enumerate(cams):  # one undistortion call per camera
        rows = view == v
        if np.any(rows):
            xn[rows] = cam.undistort_to_normalised(uv[rows])
    if N:
        K = np.ascontiguousarray(np.stack([cam.K for cam in cams]), dtype=np.float64)
        dist = np.ascontiguousarray(np.stack([cam.dist[:5] for cam in cams]), dtype=np.float64)
        cov_n = _normalised_covariance(K, dist, view, np.ascontiguousarray(xn), np.ascontiguousarray(c, np.float64),
                                       MIN_KEYPOINT_VAR_PX2)
    else:
        cov_n = cov_matrix(c, MIN_KEYPOINT_VAR_PX2)
    return Detections(sensor_ids=sensor_ids, cameras=cams, capture_time_s=times, view=view, uv_px=uv, xn=xn,
                      conf=conf, cov_n=cov_n, depth_m=depth, depth_sigma_m=depth_sigma, P=P)


@numba.njit("float64[:, :, :, ::1](float64[:, :, ::1], float64[:, ::1], int64[::1], float64[:, :, ::1], "
            "float64[:, :, ::1], float64)", cache=True)
def _normalised_covariance(
    K: NDArray[np.float64], dist: NDArray[np.float64], view: NDArray[np.int64], xn: NDArray[np.float64],
    cov3_px2: NDArray[np.float64], floor_px2: float,
) -> NDArray[np.float64]:
    """Keypoint covariances in normalised coordinates (N, J, 2, 2): J Σ Jᵀ with J the undistortion
    Jacobian (`_undistort_jacobian`) of each detection's camera (K (V, 3, 3), dist (V, 5), view (N,))
    at xn (N, J, 2), Σ from the wire's (xx, xy, yy) cov3_px2 (N, J, 3) plus floor_px2 on the diagonal
    (api.covariance.from_wire). Compiled: the same expressions per joint as the numpy functions (a
    test keeps them equal), without (N, J)-sized temporaries for every term."""
    N, J = xn.shape[0], xn.shape[1]
    out = np.empty((N, J, 2, 2))
    for n in range(N):
        v = view[n]
        k1, k2, p1, p2, k3 = dist[v, 0], dist[v, 1], dist[v, 2], dist[v, 3], dist[v, 4]
        K00, K01, K10, K11 = K[v, 0, 0], K[v, 0, 1], K[v, 1, 0], K[v, 1, 1]
        for j in range(J):
            x, y = xn[n, j, 0], xn[n, j, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            d00 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            d01 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            d11 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            a00, a01 = K00 * d00 + K01 * d01, K00 * d01 + K01 * d11
            a10, a11 = K10 * d00 + K11 * d01, K10 * d01 + K11 * d11
            det = a00 * a11 - a01 * a10
            i00, i01, i10, i11 = a11 / det, -a01 / det, -a10 / det, a00 / det
            sxx, sxy, syy = cov3_px2[n, j, 0] + floor_px2, cov3_px2[n, j, 1], cov3_px2[n, j, 2] + floor_px2
            b00, b01 = i00 * sxx + i01 * sxy, i00 * sxy + i01 * syy  # J Σ
            b10, b11 = i10 * sxx + i11 * sxy, i10 * sxy + i11 * syy
            out[n, j, 0, 0] = b00 * i00 + b01 * i01  # (J Σ) Jᵀ
            out[n, j, 0, 1] = b00 * i10 + b01 * i11
            out[n, j, 1, 0] = b10 * i00 + b11 * i01
            out[n, j, 1, 1] = b10 * i10 + b11 * i11
    return out
