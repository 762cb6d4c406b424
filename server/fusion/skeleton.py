"""Stage 3: skeleton refinement — one GTSAM factor graph over the 19 body joints of every person.

Unary Gaussian priors come from the triangulated joints and their UT covariances (floored);
joints without a measurement take the track's prediction as their prior and are flagged as not
measured. Bone-length factors (GTSAM's C++ RangeFactor between two Point3s) use the table in
api.joints.BONES or a person's own running estimate. All persons go into one graph (they do not
interact), so Levenberg–Marquardt runs once per frameset; marginal covariances come from the
Gauss–Newton information matrix at the solution, assembled and inverted in numpy (57×57 per
person — much cheaper than gtsam.Marginals from Python).

Two solvers for the same graph: `gtsam` (LevenbergMarquardtOptimizer over PriorFactorPoint3 and
RangeFactor3) and `numpy`, the same factors and LM batched over persons, whose step also keeps the
curvature of stretched bones (Newton instead of Gauss–Newton there). Same optimum (a test keeps
them equal); measured on Shelf 300–450 (2–3 persons), refine() CPU median 1.4 vs 1.6 ms, p95 2.5 vs
5.9 ms — on limbs measured several σ too long Gauss–Newton crawls (20+ iterations). `numpy` is the
default for that tail.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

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
LM_MAX_ITERATIONS: Final = 10
LM_RELATIVE_TOL: Final = 1e-4
# GTSAM's LevenbergMarquardtParams defaults, reproduced by the numpy solver.
LM_LAMBDA_INITIAL: Final = 1e-5
LM_LAMBDA_FACTOR: Final = 10.0
# GTSAM's default absolute error tolerance (whitened cost units): a smaller decrease is converged.
LM_ABSOLUTE_TOL: Final = 1e-5

SkeletonSolver = Literal["numpy", "gtsam"]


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


def refine(
    inp: SkeletonInput, solver: SkeletonSolver = "numpy", relative_tol: float = LM_RELATIVE_TOL,
    absolute_tol: float = LM_ABSOLUTE_TOL,
) -> SkeletonEstimate:
    """Solve all persons' skeleton graphs and return joints with marginal covariances.

    LM stops when the relative cost decrease falls below `relative_tol` or the absolute one below
    `absolute_tol` (GTSAM's two criteria).
    """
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
    prior_xyz = np.where(in_graph[..., None], prior_xyz, 0.0)
    init = np.where(predicted[..., None], inp.pred_xyz_m, inp.xyz_m)
    # A prediction far from a fresh measurement (a wrong or stale track) is a poor start.
    far = measured & predicted & (np.linalg.norm(inp.pred_xyz_m - inp.xyz_m, axis=-1) > 0.3)
    init = np.where(far[..., None], inp.xyz_m, init)
    init = np.where(in_graph[..., None], init, 0.0)
    bone_ok = in_graph[:, BONE_PAIRS[:, 0]] & in_graph[:, BONE_PAIRS[:, 1]]  # (K, 18)

    solve = _solve_gtsam if solver == "gtsam" else _solve_numpy
    xyz = solve(prior_xyz, prior_cov, in_graph, inp.bone_mean_m, inp.bone_sigma_m, bone_ok, init,
                relative_tol, absolute_tol)
    xyz = np.where(in_graph[..., None], xyz, np.nan)
    cov = marginal_covariances(xyz, prior_cov, in_graph, inp.bone_sigma_m, bone_ok)
    return SkeletonEstimate(xyz_m=xyz, cov_m2=cov, measured=measured)


def _solve_gtsam(
    prior_xyz: NDArray[np.float64], prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_],
    init: NDArray[np.float64], relative_tol: float, absolute_tol: float,
) -> NDArray[np.float64]:
    K = prior_xyz.shape[0]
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
                base + int(BONE_PAIRS[b, 0]), base + int(BONE_PAIRS[b, 1]), float(bone_mean[k, b]),
                gtsam.noiseModel.Isotropic.Sigma(1, float(bone_sigma[k, b]))))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(absolute_tol)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    xyz = np.full((K, N_BODY, 3), np.nan)
    keys = np.flatnonzero(in_graph.reshape(-1))
    xyz.reshape(-1, 3)[keys] = gtsam.utilities.extractPoint3(result)  # rows in key order
    return xyz


def _bone_jacobian(
    xyz: NDArray[np.float64], bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64],
    bone_ok: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Whitened range residuals r (K, 18) and their Jacobian A (K, 18, 57) (zero for absent bones).

    r = (‖x_a − x_b‖ − mean)/σ; ∂r/∂x_a = uᵀ/σ, ∂r/∂x_b = −uᵀ/σ with u the unit vector b→a.
    """
    K = xyz.shape[0]
    a, b = BONE_PAIRS[:, 0], BONE_PAIRS[:, 1]
    d = xyz[:, a] - xyz[:, b]
    length = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(length, 1e-9)[..., None]
    okf = bone_ok.astype(np.float64)
    r = (length - bone_mean) / bone_sigma * okf
    g = u * (okf / bone_sigma)[..., None]
    A = np.zeros((K, len(BONE_PAIRS), N_BODY, 3))
    rows = np.arange(len(BONE_PAIRS))
    A[:, rows, a] = g
    A[:, rows, b] = -g
    return r, A.reshape(K, len(BONE_PAIRS), 3 * N_BODY)


def _stretch_curvature(
    xyz: NDArray[np.float64], bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64],
    bone_ok: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Second-order term ρ ∇²ρ of the stretched range factors as a matrix square root Q (K, 36, 57).

    For ρ = (d − mean)/σ the Hessian of ½ρ² is ∇ρ∇ρᵀ + ρ ∇²ρ, with ∇²ρ = (I − u uᵀ)/(d σ) on the
    (a, a), (b, b) blocks and its negative on (a, b). Gauss–Newton drops the second term, which
    makes it crawl (linear convergence) when a limb is measured several σ too long — common on
    Shelf. Adding it where ρ > 0 (there it is PSD) restores Newton's quadratic convergence; the
    optimum is unchanged. QᵀQ is the term: rows √(ρ/(dσ))·[e_i at a, −e_i at b], e_1, e_2 ⟂ u.
    """
    K = xyz.shape[0]
    nb = len(BONE_PAIRS)
    a, b = BONE_PAIRS[:, 0], BONE_PAIRS[:, 1]
    d = xyz[:, a] - xyz[:, b]
    length = np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
    u = d / length[..., None]
    rho = (length - bone_mean) / bone_sigma
    scale = np.sqrt(np.where(bone_ok & (rho > 0), rho / (length * bone_sigma), 0.0))  # (K, 18)
    helper = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = np.cross(u, helper)
    e1 /= np.maximum(np.linalg.norm(e1, axis=-1, keepdims=True), 1e-12)  # zero only for absent bones
    e2 = np.cross(u, e1)
    Q = np.zeros((K, nb, 2, N_BODY, 3))
    rows = np.arange(nb)
    for i, e in enumerate((e1, e2)):
        g = e * scale[..., None]
        Q[:, rows, i, a] = g
        Q[:, rows, i, b] = -g
    return Q.reshape(K, 2 * nb, 3 * N_BODY)


def _prior_information(prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Block-diagonal prior information (K, 57, 57); identity for joints outside the graph."""
    K = prior_cov.shape[0]
    H = np.zeros((K, N_BODY, 3, N_BODY, 3))
    idx = np.arange(N_BODY)
    info = np.where(in_graph[..., None, None], np.linalg.inv(prior_cov), np.eye(3))
    H[:, idx, :, idx, :] = np.swapaxes(info, 0, 1)
    return H.reshape(K, 3 * N_BODY, 3 * N_BODY)


def _solve_numpy(
    prior_xyz: NDArray[np.float64], prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_],
    init: NDArray[np.float64], relative_tol: float, absolute_tol: float,
) -> NDArray[np.float64]:
    """Levenberg–Marquardt on the same graph, batched over persons (λ per person, as GTSAM's).

    Differs from GTSAM's only in the step: the curvature of stretched bones is kept (see
    _stretch_curvature), so it takes fewer iterations to the same optimum.
    """
    K = prior_xyz.shape[0]
    n = 3 * N_BODY
    Hp = _prior_information(prior_cov, in_graph)
    mu = prior_xyz.reshape(K, n)
    gmask = np.repeat(in_graph, 3, axis=1).astype(np.float64)  # (K, 57)

    def cost_terms(x: NDArray[np.float64], ix: NDArray[np.int64]) -> tuple[NDArray[np.float64], ...]:
        """Cost (k,), prior gradient Σ⁻¹e (k, 57), bone residuals and Jacobian of persons ix at x."""
        e = (x - mu[ix]) * gmask[ix]
        He = np.matmul(Hp[ix], e[..., None])[..., 0]
        r, A = _bone_jacobian(x.reshape(-1, N_BODY, 3), bone_mean[ix], bone_sigma[ix], bone_ok[ix])
        cost = 0.5 * (np.sum(e * He, axis=1) + np.sum(r * r, axis=1))
        return cost, He, r, A

    everyone = np.arange(K)
    x = init.reshape(K, n).copy()
    lam = np.full(K, LM_LAMBDA_INITIAL)
    cost, He, r, A = cost_terms(x, everyone)
    active = np.ones(K, dtype=bool)
    eye = np.eye(n)
    for _ in range(LM_MAX_ITERATIONS):
        ia = np.flatnonzero(active)  # persons still iterating: solve only those
        if ia.size == 0:
            break
        At = np.swapaxes(A[ia], 1, 2)
        Q = _stretch_curvature(x[ia].reshape(-1, N_BODY, 3), bone_mean[ia], bone_sigma[ia], bone_ok[ia])
        H = Hp[ia] + np.matmul(At, A[ia]) + np.matmul(np.swapaxes(Q, 1, 2), Q)
        grad = He[ia] + np.matmul(At, r[ia][..., None])[..., 0]
        pending = np.arange(ia.size)  # positions in ia still looking for a cost-lowering step
        while pending.size:
            ip = ia[pending]
            step = np.linalg.solve(H[pending] + lam[ip, None, None] * eye, -grad[pending][..., None])[..., 0]
            step *= gmask[ip]
            # Decrease the linearised model promises; below the absolute tolerance we are converged.
            promised = -np.sum(grad[pending] * step, axis=1) - 0.5 * np.sum(
                step * np.matmul(H[pending], step[..., None])[..., 0], axis=1)
            x_new = x[ip] + step
            c_new, He_new, r_new, A_new = cost_terms(x_new, ip)
            better = c_new <= cost[ip]
            ok = ip[better]
            decrease = cost[ok] - c_new[better]
            rel = decrease / np.maximum(cost[ok], 1e-300)
            x[ok], He[ok], r[ok], A[ok], cost[ok] = x_new[better], He_new[better], r_new[better], \
                A_new[better], c_new[better]
            lam[ok] /= LM_LAMBDA_FACTOR
            active[ok] = (rel > relative_tol) & (decrease > absolute_tol)
            bad = ip[~better]
            lam[bad] *= LM_LAMBDA_FACTOR
            gave_up = (lam[bad] >= 1e5) | (promised[~better] <= absolute_tol)
            active[bad[gave_up]] = False
            pending = pending[~better][~gave_up]
    return x.reshape(K, N_BODY, 3)


def marginal_covariances(
    xyz: NDArray[np.float64], prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_],
) -> NDArray[np.float64]:
    """Marginal joint covariances (K, 19, 3, 3) = blocks of the inverse Gauss–Newton information.

    Information: Σ_prior⁻¹ on the diagonal blocks plus AᵀA of the whitened range factors (a factor
    between a and b with unit direction u adds u uᵀ/σ² to (a,a), (b,b) and −u uᵀ/σ² to (a,b), (b,a)).
    """
    K = xyz.shape[0]
    _, A = _bone_jacobian(np.nan_to_num(xyz), np.zeros_like(bone_sigma), bone_sigma, bone_ok)
    H = _prior_information(prior_cov, in_graph) + np.matmul(np.swapaxes(A, 1, 2), A)
    Sigma = np.linalg.inv(H).reshape(K, N_BODY, 3, N_BODY, 3)
    idx = np.arange(N_BODY)
    cov = Sigma[:, idx, :, idx, :].swapaxes(0, 1)
    return np.where(in_graph[..., None, None], cov, np.nan)
