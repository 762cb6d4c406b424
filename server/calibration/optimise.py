"""Stage 4: one optimisation cycle — a GTSAM factor graph over all camera poses and the 3D joints
of the selected hypotheses.

Variables: camera poses x_c (Pose3 = T_world_camera, OpenCV axes) and joint landmarks l_k
(Point3, world metres). Factors: a prior on every pose from the current estimate and its
(predicted) covariance, a near-exact prior on the reference camera (the gauge), and a projection
factor for every (camera, joint) observation in normalised coordinates (keypoints are undistorted
upstream, so the calibration is the unit Cal3_S2) with the keypoint's 2×2 covariance under a
Geman–McClure kernel (robust_width). Landmarks start from the DLT with the current estimate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import gtsam
import numpy as np
from numpy.typing import NDArray

from server.calibration.checks import components
from server.calibration.hypotheses import Hypothesis
from server.calibration.landmarks import projection_matrices, reprojection_norm, triangulate

# The reference camera's prior: tight enough to fix the gauge, loose enough to keep the
# information matrix well conditioned (1e-6 rad / 1 µm).
REFERENCE_SIGMA: Final = 1e-6
ROBUST_MEDIAN_FACTOR: Final = 1.0
SCALE_SIGMA_M: Final = 1e-4
MIN_ANCHOR_OBSERVATIONS: Final = 30
_UNIT_K: Final = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)


def X(c: int) -> int:
    return int(gtsam.symbol("x", c))


def L(k: int) -> int:
    return int(gtsam.symbol("l", k))


@dataclass(frozen=True)
class Observations:
    """Dense observations of H hypotheses in C cameras.

    xn: (H, C, 17, 2); conf: (H, C, 17), 0 = none; cov_n: (H, C, 17, 2, 2) (identity where none).
    """

    xn: NDArray[np.float64]
    conf: NDArray[np.float64]
    cov_n: NDArray[np.float64]


def stack_observations(hyps: Sequence[Hypothesis], n_cameras: int) -> Observations:
    H, Jn = len(hyps), 17
    xn = np.zeros((H, n_cameras, Jn, 2))
    conf = np.zeros((H, n_cameras, Jn))
    cov = np.broadcast_to(np.eye(2), (H, n_cameras, Jn, 2, 2)).copy()
    for h, hyp in enumerate(hyps):
        xn[h, hyp.camera], conf[h, hyp.camera], cov[h, hyp.camera] = hyp.xn, hyp.conf, hyp.cov_n
    return Observations(xn, conf, cov)


@dataclass(frozen=True)
class CycleResult:
    """Solved poses T_world_camera (C, 4, 4) and their marginal covariances (C, 6, 6) ([ω, v]);
    n_obs (C,) projection factors per camera; co_observed (C, C) cameras sharing a landmark;
    reproj_px_before / after: mean reprojection error over all factors, pixels; view_px (H, C):
    median reprojection error (px) of each hypothesis' joints in each camera after the solve (NaN
    where not observed); marginals_ok: False when the marginals could not be computed (cov is then
    the prior's); variance_factor: the a-posteriori variance of unit weight (variance_factor()),
    actual over claimed keypoint variance; xyz_world_m (H, 17, 3): the solved landmarks (NaN where
    none); used (H, C, 17): the observations that have a projection factor."""

    T_world_camera: NDArray[np.float64]
    cov: NDArray[np.float64]
    n_obs: NDArray[np.int64]
    co_observed: NDArray[np.bool_]
    reproj_px_before: float
    reproj_px_after: float
    n_landmarks: int
    view_px: NDArray[np.float64] | None = None
    marginals_ok: bool = True
    variance_factor: float = float("nan")
    xyz_world_m: NDArray[np.float64] | None = None
    used: NDArray[np.bool_] | None = None


def reprojection_px(
    xyz_world_m: NDArray[np.float64], obs: Observations, T_world_camera: NDArray[np.float64],
    focal_px: NDArray[np.float64], used: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Reprojection error (H, C, J) in pixels (normalised error × the camera's focal length), NaN where
    not `used`."""
    err = reprojection_norm(xyz_world_m, obs.xn, projection_matrices(T_world_camera)) * focal_px[None, :, None]
    return np.where(used, err, np.nan)


def mean_reprojection_px(
    xyz_world_m: NDArray[np.float64], obs: Observations, T_world_camera: NDArray[np.float64],
    focal_px: NDArray[np.float64], used: NDArray[np.bool_],
) -> float:
    """Mean reprojection error in pixels (normalised error × the camera's focal length) over `used`."""
    err = reprojection_px(xyz_world_m, obs, T_world_camera, focal_px, used)
    return float(np.nanmean(err)) if np.any(used & np.isfinite(err)) else float("nan")


def whitened_sq_dense(
    xyz_world_m: NDArray[np.float64], obs: Observations, T_world_camera: NDArray[np.float64],
    used: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Squared Mahalanobis residuals rᵀ Σ⁻¹ r (H, C, J) of the observations under their keypoint
    covariances (normalised coordinates), NaN where not `used`."""
    P = projection_matrices(T_world_camera)
    pc = np.einsum("cab,hjb->hcja", P[:, :, :3], np.nan_to_num(xyz_world_m)) + P[None, :, None, :, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = pc[..., :2] / pc[..., 2:3] - obs.xn
    out = np.full(used.shape, np.nan)
    ru = r[used]
    out[used] = np.einsum("ni,ni->n", ru, np.linalg.solve(obs.cov_n[used], ru[..., None])[..., 0])
    return out


def whitened_sq(
    xyz_world_m: NDArray[np.float64], obs: Observations, T_world_camera: NDArray[np.float64],
    used: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Squared Mahalanobis residuals rᵀ Σ⁻¹ r (N,) of the `used` observations under their keypoint
    covariances (normalised coordinates)."""
    d2 = whitened_sq_dense(xyz_world_m, obs, T_world_camera, used)[used]
    return d2[np.isfinite(d2)]


def variance_factor(d2: NDArray[np.float64], n_landmarks: int, n_free_poses: int) -> float:
    """Robust a-posteriori variance of unit weight from squared Mahalanobis residuals d2 (N,) of 2D
    observations: median(d2) / median(χ²₂) (= 2 ln 2), robust to the mixed views, times
    n / (n − p) for the dof the solve absorbed (2 per observation, 3 per landmark, 6 per free pose).
    1 when the keypoint covariances are honest; the marginals scale with it."""
    n = 2 * d2.size
    dof = n - 3 * n_landmarks - 6 * n_free_poses
    if d2.size == 0 or dof <= 0:
        return float("nan")
    return float(np.median(d2) / (2.0 * np.log(2.0)) * n / dof)


def scale_anchor(
    T_est: NDArray[np.float64], co_observed: NDArray[np.bool_], n_obs: NDArray[np.int64], ref_index: int,
) -> int | None:
    """The camera whose distance to the reference fixes the graph's scale: the farthest one in the
    reference's connected group with at least MIN_ANCHOR_OBSERVATIONS observations (None if none)."""
    label = components(co_observed | np.eye(len(n_obs), dtype=bool))
    ok = (label == label[ref_index]) & (n_obs >= MIN_ANCHOR_OBSERVATIONS)
    ok[ref_index] = False
    if not np.any(ok):
        return None
    d = np.linalg.norm(T_est[:, :3, 3] - T_est[ref_index, :3, 3], axis=-1)
    return int(np.argmax(np.where(ok, d, -1.0)))


def robust_width(
    err_norm: NDArray[np.float64], cov_n: NDArray[np.float64], used: NDArray[np.bool_], k_min: float
) -> float:
    """Geman–McClure width for this cycle, whitened units: `ROBUST_MEDIAN_FACTOR` × the median
    whitened residual at the initial landmarks, at least k_min.

    Misassociated views (≈ 10 % of the simulated lab's, 50–150 px off) need a redescending kernel
    — Huber's constant pull lets them bend the poses — but at a 10° initial error every residual
    is many σ: a fixed narrow width would call them all outliers and the poses would not move.
    The width follows the calibration's state and narrows as it converges.
    """
    if not np.any(used):
        return k_min
    sigma = np.sqrt(0.5 * (cov_n[..., 0, 0] + cov_n[..., 1, 1]))
    whitened = err_norm[used] / sigma[used]
    return float(max(k_min, ROBUST_MEDIAN_FACTOR * np.median(whitened)))


def solve_cycle(
    hyps: Sequence[Hypothesis], T_est: NDArray[np.float64], P_prior: NDArray[np.float64],
    ref_index: int, focal_px: NDArray[np.float64], robust_k: float, max_iterations: int,
    landmark_prior_sigma_m: float | None = None,
) -> CycleResult:
    """Build and solve one graph. T_est: (C, 4, 4); P_prior: (C, 6, 6) prior covariance per camera.

    landmark_prior_sigma_m: a weak prior on every landmark at its solved position, added after the
    solve (None: none), so that a landmark whose views the robust kernel has all but switched off
    keeps the marginals computable (large graphs: bundle.py). In the solve itself it shifted the
    result (the mixed-view test: 0.015 m off instead of < 0.01 m)."""
    C = T_est.shape[0]
    obs = stack_observations(hyps, C)
    xyz0 = triangulate(obs.xn, obs.conf, projection_matrices(T_est))  # (H, 17, 3)
    used = (obs.conf > 0) & np.isfinite(xyz0[:, None, :, 0])
    # Observations behind the camera cannot be projected; drop them (and joints left with < 2 views).
    err0 = reprojection_norm(np.nan_to_num(xyz0), obs.xn, projection_matrices(T_est))
    used &= np.isfinite(err0)
    used &= (used.sum(axis=1) >= 2)[:, None, :]

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    ref_noise = gtsam.noiseModel.Isotropic.Sigma(6, REFERENCE_SIGMA)
    for c in range(C):
        pose = gtsam.Pose3(T_est[c])
        values.insert(X(c), pose)
        noise = ref_noise if c == ref_index else gtsam.noiseModel.Gaussian.Covariance(P_prior[c])
        graph.add(gtsam.PriorFactorPose3(X(c), pose, noise))
    kernel = gtsam.noiseModel.mEstimator.GemanMcClure.Create(
        robust_width(err0, obs.cov_n, used, robust_k))
    h_idx, c_idx, j_idx = np.nonzero(used)
    landmark = h_idx * 17 + j_idx
    for k in np.unique(landmark):
        values.insert(L(int(k)), xyz0[k // 17, k % 17])
    for h, c, j, k in zip(h_idx.tolist(), c_idx.tolist(), j_idx.tolist(), landmark.tolist(), strict=True):
        noise = gtsam.noiseModel.Robust.Create(kernel, gtsam.noiseModel.Gaussian.Covariance(obs.cov_n[h, c, j]))
        graph.add(gtsam.GenericProjectionFactorCal3_S2(obs.xn[h, c, j], noise, X(c), L(k), _UNIT_K))

    seen = used.any(axis=2)  # (H, C)
    co = (seen.T.astype(np.int64) @ seen.astype(np.int64)) > 0
    anchor = scale_anchor(T_est, co, used.sum(axis=(0, 2)), ref_index)
    if anchor is not None:
        # Projections cannot see scale: pin the reference–anchor distance at its current value
        # so the free scale does not leak into every camera's translation (refine.py then keeps
        # the scale at the initial guess's).
        d_m = float(np.linalg.norm(T_est[anchor, :3, 3] - T_est[ref_index, :3, 3]))
        graph.add(gtsam.RangeFactorPose3(X(ref_index), X(anchor), d_m,
                                         gtsam.noiseModel.Isotropic.Sigma(1, SCALE_SIGMA_M)))
    before = mean_reprojection_px(xyz0, obs, T_est, focal_px, used)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    T_out = np.stack([result.atPose3(X(c)).matrix() for c in range(C)])
    xyz = np.full_like(xyz0, np.nan)
    for k in np.unique(landmark).tolist():
        xyz[k // 17, k % 17] = result.atPoint3(L(k))
    cov = np.array(P_prior, copy=True)
    marginals_ok = False
    if landmark_prior_sigma_m is not None:  # after the solve: for the marginals only, at the solution
        lm_noise = gtsam.noiseModel.Isotropic.Sigma(3, landmark_prior_sigma_m)
        for k in np.unique(landmark).tolist():
            graph.add(gtsam.PriorFactorPoint3(L(k), result.atPoint3(L(k)), lm_noise))
    try:
        marginals = gtsam.Marginals(graph, result)
        for c in range(C):
            cov[c] = marginals.marginalCovariance(X(c))
        marginals_ok = True
    except RuntimeError:  # indeterminant system: keep the priors' covariance
        pass
    n_obs = used.sum(axis=(0, 2)).astype(np.int64)
    err = reprojection_px(xyz, obs, T_out, focal_px, used)
    with np.errstate(all="ignore"):
        view_px = np.full(err.shape[:2], np.nan)
        seen_any = np.any(np.isfinite(err), axis=2)
        view_px[seen_any] = np.nanmedian(err[seen_any], axis=-1)
    after = float(np.nanmean(err)) if np.any(np.isfinite(err)) else float("nan")
    n_lm = int(np.unique(landmark).size)
    vf = variance_factor(whitened_sq(xyz, obs, T_out, used & np.isfinite(err)), n_lm, int(np.sum(n_obs > 0)) - 1)
    return CycleResult(T_out, cov, n_obs, co, before, after, n_lm, view_px, marginals_ok, vf, xyz, used)
