"""Stage 3: skeleton refinement — one GTSAM factor graph over the 19 body joints of every person.

Unary Gaussian priors come from the triangulated joints and their UT covariances (floored);
joints without a measurement take the track's prediction as their prior and are flagged as not
measured. Bone-length factors (GTSAM's C++ RangeFactor between two Point3s) use the table in
api.joints.BONES or a person's own running estimate. All persons go into one graph (they do not
interact), so Levenberg–Marquardt runs once per frameset; marginal covariances come from the
Gauss–Newton information matrix at the solution, assembled and inverted in numpy (a small
block-tridiagonal 57×57 per person — much cheaper than gtsam.Marginals from Python).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import gtsam
import numpy as np
from numpy.typing import NDArray

from api.joints import BONE_MEAN_M, BONE_PAIRS, BONE_SIGMA_M, N_BODY, coco_to_body

# The UT covariance only reflects keypoint noise; calibration error and the mismatch between a
# 2D keypoint and a 3D joint centre are not in it. (1.5 cm)² per axis keeps the priors honest.
MEASUREMENT_COV_FLOOR_M2: Final = 0.015**2
# A prediction used as the prior of an unmeasured joint is never trusted more than (3 cm)².
PREDICTION_COV_FLOOR_M2: Final = 0.03**2
# LM stopping: the problem is nearly linear near the triangulation; a handful of iterations do.
LM_MAX_ITERATIONS: Final = 20
LM_RELATIVE_TOL: Final = 1e-4


@dataclass(frozen=True)
class SkeletonInput:
    """Per person (K of them), body-model joints (19) in the world frame, metres.

    xyz_m: (K, 19, 3) measured joints (NaN = no measurement); cov_m2: (K, 19, 3, 3).
    pred_xyz_m / pred_cov_m2: (K, 19, 3) / (K, 19, 3, 3) track prediction, NaN rows without one.
    bone_mean_m / bone_sigma_m: (K, 18) bone statistics to use per person.
    """

    xyz_m: NDArray[np.float64]
    cov_m2: NDArray[np.float64]
    pred_xyz_m: NDArray[np.float64]
    pred_cov_m2: NDArray[np.float64]
    bone_mean_m: NDArray[np.float64]
    bone_sigma_m: NDArray[np.float64]


@dataclass(frozen=True)
class SkeletonEstimate:
    """Refined joints: xyz_m (K, 19, 3), cov_m2 (K, 19, 3, 3) marginals; NaN where not estimated.

    measured: (K, 19) joint had a triangulated measurement this frameset.
    """

    xyz_m: NDArray[np.float64]
    cov_m2: NDArray[np.float64]
    measured: NDArray[np.bool_]

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.xyz_m[..., 0])


def body_from_coco(
    xyz_coco: NDArray[np.float64], cov_coco: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """COCO joints (K, 17, 3) and covariances (K, 17, 3, 3) -> body model (K, 19, 3), (K, 19, 3, 3).

    Neck/pelvis are means of shoulders/hips; their covariance is (Σa + Σb)/4 (independent errors).
    """
    xyz = coco_to_body(xyz_coco)
    flat = cov_coco.reshape(*cov_coco.shape[:2], 9)
    cov = coco_to_body(flat).reshape(*xyz.shape[:2], 3, 3) * np.r_[np.ones(17), 0.5, 0.5][:, None, None]
    return xyz, cov


def default_bones(k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The reference bone table for k persons: (k, 18) means and σ."""
    return np.tile(BONE_MEAN_M, (k, 1)), np.tile(BONE_SIGMA_M, (k, 1))


def refine(inp: SkeletonInput) -> SkeletonEstimate:
    """Solve all persons' skeleton graphs (one LM run) and return joints with marginal covariances."""
    K = inp.xyz_m.shape[0]
    measured = np.isfinite(inp.xyz_m[..., 0])
    predicted = np.isfinite(inp.pred_xyz_m[..., 0])
    in_graph = measured | predicted
    if K == 0:
        return SkeletonEstimate(inp.xyz_m.copy(), inp.cov_m2.copy(), measured)

    prior_xyz = np.where(measured[..., None], inp.xyz_m, inp.pred_xyz_m)
    prior_cov = np.where(measured[..., None, None],
                         inp.cov_m2 + MEASUREMENT_COV_FLOOR_M2 * np.eye(3),
                         inp.pred_cov_m2 + PREDICTION_COV_FLOOR_M2 * np.eye(3))
    prior_cov = np.where(in_graph[..., None, None], prior_cov, np.eye(3))
    init = np.where(predicted[..., None], inp.pred_xyz_m, inp.xyz_m)
    # A prediction far from a fresh measurement (a wrong or stale track) is a poor start.
    far = measured & predicted & (np.linalg.norm(inp.pred_xyz_m - inp.xyz_m, axis=-1) > 0.3)
    init = np.where(far[..., None], inp.xyz_m, init)
    bone_ok = in_graph[:, BONE_PAIRS[:, 0]] & in_graph[:, BONE_PAIRS[:, 1]]  # (K, 18)

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(K):  # Python loop only to build the graph; the solve is one C++ call
        base = k * N_BODY
        for j in np.flatnonzero(in_graph[k]):
            key = base + int(j)
            graph.add(gtsam.PriorFactorPoint3(
                key, prior_xyz[k, j], gtsam.noiseModel.Gaussian.Covariance(prior_cov[k, j])))
            values.insert(key, init[k, j])
        for b in np.flatnonzero(bone_ok[k]):
            graph.add(gtsam.RangeFactor3(
                base + int(BONE_PAIRS[b, 0]), base + int(BONE_PAIRS[b, 1]), float(inp.bone_mean_m[k, b]),
                gtsam.noiseModel.Isotropic.Sigma(1, float(inp.bone_sigma_m[k, b]))))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(LM_RELATIVE_TOL)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

    xyz = np.full((K, N_BODY, 3), np.nan)
    keys = np.flatnonzero(in_graph.reshape(-1))
    pts = gtsam.utilities.extractPoint3(result)  # rows in key order
    xyz.reshape(-1, 3)[keys] = pts
    cov = marginal_covariances(xyz, prior_cov, in_graph, inp.bone_sigma_m, bone_ok)
    return SkeletonEstimate(xyz_m=xyz, cov_m2=cov, measured=measured)


def marginal_covariances(
    xyz: NDArray[np.float64], prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Marginal joint covariances (K, 19, 3, 3) = blocks of the inverse Gauss–Newton information.

    Information: Σ_prior⁻¹ on the diagonal blocks; a range factor between a and b with unit
    direction u adds u uᵀ/σ² to (a,a) and (b,b) and −u uᵀ/σ² to (a,b), (b,a).
    """
    K = xyz.shape[0]
    n = 3 * N_BODY
    H = np.zeros((K, N_BODY, 3, N_BODY, 3))
    info = np.linalg.inv(prior_cov)
    idx = np.arange(N_BODY)
    H[:, idx, :, idx, :] = np.swapaxes(np.where(in_graph[..., None, None], info, np.eye(3)), 0, 1)
    a, b = BONE_PAIRS[:, 0], BONE_PAIRS[:, 1]
    d = xyz[:, a] - xyz[:, b]
    u = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    uu = np.einsum("kbi,kbj->kbij", u, u) / bone_sigma[..., None, None] ** 2
    uu = np.where(bone_ok[..., None, None], np.nan_to_num(uu), 0.0)
    for bi in range(len(BONE_PAIRS)):  # 18 bones, each touching 4 blocks of all persons at once
        H[:, a[bi], :, a[bi], :] += uu[:, bi]
        H[:, b[bi], :, b[bi], :] += uu[:, bi]
        H[:, a[bi], :, b[bi], :] -= uu[:, bi]
        H[:, b[bi], :, a[bi], :] -= uu[:, bi]
    Sigma = np.linalg.inv(H.reshape(K, n, n)).reshape(K, N_BODY, 3, N_BODY, 3)
    cov = Sigma[:, idx, :, idx, :].swapaxes(0, 1)
    return np.where(in_graph[..., None, None], cov, np.nan)
