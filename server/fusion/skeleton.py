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
from typing import Any, Final, Literal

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

    # The priors' information is used by the numpy solver and by the marginals: computed once.
    Hp = _prior_information(prior_cov, in_graph)
    if solver == "gtsam":
        xyz = _solve_gtsam(prior_xyz, prior_cov, in_graph, inp.bone_mean_m, inp.bone_sigma_m, bone_ok, init,
                           relative_tol, absolute_tol)
    else:
        xyz = _solve_numpy(prior_xyz, Hp, in_graph, inp.bone_mean_m, inp.bone_sigma_m, bone_ok, init,
                           relative_tol, absolute_tol)
    xyz = np.where(in_graph[..., None], xyz, np.nan)
    cov = marginal_covariances(xyz, prior_cov, in_graph, inp.bone_sigma_m, bone_ok, Hp)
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


# Bone incidence: row b has +1 at joint a and −1 at joint b, so INC @ x (19, 3) are the bone vectors
# a − b and INC.T @ f scatters per-bone forces back onto joints (one matmul instead of fancy indexing).
_INC: Final = np.zeros((len(BONE_PAIRS), N_BODY))
_INC[np.arange(len(BONE_PAIRS)), BONE_PAIRS[:, 0]] = 1.0
_INC[np.arange(len(BONE_PAIRS)), BONE_PAIRS[:, 1]] = -1.0
# INC[b, i]·INC[b, j] flattened (18, 19·19): a per-bone 3×3 block G_b lands at (a, a), (b, b) with
# + and at (a, b), (b, a) with −; all bones' blocks are summed by one matrix product.
_PAIR: Final = (_INC[:, :, None] * _INC[:, None, :]).reshape(len(BONE_PAIRS), N_BODY * N_BODY)


def _bone_terms(
    xyz: NDArray[np.float64], bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64],
    bone_ok: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Whitened range residuals r (K, 18), unit bone directions u (K, 18, 3), lengths (K, 18) and the
    gradient of ½Σr² with respect to the joints (K, 57) (zero for absent bones).

    r = (‖x_a − x_b‖ − mean)/σ; ∂r/∂x_a = uᵀ/σ, ∂r/∂x_b = −uᵀ/σ with u the unit vector b→a.
    """
    d = np.matmul(_INC, xyz)  # (K, 18, 3)
    length = np.maximum(np.sqrt(np.einsum("kbi,kbi->kb", d, d)), 1e-9)
    u = d / length[..., None]
    okf = bone_ok / bone_sigma  # (K, 18): 1/σ where the bone is in the graph, else 0
    r = (length - bone_mean) * okf
    grad = np.matmul(_INC.T, u * (r * okf)[..., None]).reshape(-1, 3 * N_BODY)
    return r, u, length, grad


def _bone_hessian(
    u: NDArray[np.float64], length: NDArray[np.float64], r: NDArray[np.float64],
    bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_], curvature: bool,
) -> NDArray[np.float64]:
    """Hessian (K, 57, 57) of the range factors' ½Σr²: Gauss–Newton u uᵀ/σ² per bone, plus (with
    `curvature`) the second-order term r ∇²r = r/(d σ) (I − u uᵀ) of stretched bones (r > 0).

    Gauss–Newton drops the second-order term, which makes it crawl (linear convergence) when a limb
    is measured several σ too long — common on Shelf. Adding it where r > 0 (there it is PSD)
    restores Newton's quadratic convergence; the optimum is unchanged.
    """
    K, nb = u.shape[:2]
    okf = bone_ok / bone_sigma
    uu = u[..., :, None] * u[..., None, :]  # (K, 18, 3, 3)
    G = uu * (okf * okf)[..., None, None]
    if curvature:
        c = np.where(r > 0, r * okf / length, 0.0)
        G = G + c[..., None, None] * (np.eye(3) - uu)
    H = np.matmul(np.swapaxes(G.reshape(K, nb, 9), 1, 2), _PAIR)  # (K, 9, 19·19)
    return H.reshape(K, 3, 3, N_BODY, N_BODY).transpose(0, 3, 1, 4, 2).reshape(K, 3 * N_BODY, 3 * N_BODY)


def _prior_information(prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Block-diagonal prior information (K, 57, 57); identity for joints outside the graph."""
    K = prior_cov.shape[0]
    H = np.zeros((K, N_BODY, 3, N_BODY, 3))
    idx = np.arange(N_BODY)
    info = np.where(in_graph[..., None, None], np.linalg.inv(prior_cov), np.eye(3))
    H[:, idx, :, idx, :] = np.swapaxes(info, 0, 1)
    return H.reshape(K, 3 * N_BODY, 3 * N_BODY)


def _solve_numpy(
    prior_xyz: NDArray[np.float64], Hp: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_],
    init: NDArray[np.float64], relative_tol: float, absolute_tol: float,
) -> NDArray[np.float64]:
    """Levenberg–Marquardt on the same graph, batched over persons (λ per person, as GTSAM's).

    Differs from GTSAM's only in the step: the curvature of stretched bones is kept (see
    _bone_hessian), so it takes fewer iterations to the same optimum. Hp: (K, 57, 57) the priors'
    information (`_prior_information`).
    """
    K = prior_xyz.shape[0]
    n = 3 * N_BODY
    mu = prior_xyz.reshape(K, n)
    gmask = np.repeat(in_graph, 3, axis=1).astype(np.float64)  # (K, 57)

    def rows(a: NDArray[Any], ix: NDArray[np.int64]) -> NDArray[Any]:
        """a[ix], without the copy when ix is everyone (a sorted subset of all K persons)."""
        return a if ix.size == K else a[ix]

    def cost_terms(x: NDArray[np.float64], ix: NDArray[np.int64]) -> tuple[NDArray[np.float64], ...]:
        """Cost (k,), gradient (k, 57), bone residuals, directions and lengths of persons ix at x."""
        e = (x - rows(mu, ix)) * rows(gmask, ix)
        He = np.matmul(rows(Hp, ix), e[..., None])[..., 0]
        r, u, length, g_bone = _bone_terms(x.reshape(-1, N_BODY, 3), rows(bone_mean, ix),
                                           rows(bone_sigma, ix), rows(bone_ok, ix))
        cost = 0.5 * (np.einsum("ki,ki->k", e, He) + np.einsum("kb,kb->k", r, r))
        return cost, He + g_bone, r, u, length

    everyone = np.arange(K)
    x = init.reshape(K, n).copy()
    lam = np.full(K, LM_LAMBDA_INITIAL)
    cost, grad, r, u, length = cost_terms(x, everyone)
    active = np.ones(K, dtype=bool)
    eye = np.eye(n)
    for _ in range(LM_MAX_ITERATIONS):
        ia = np.flatnonzero(active)  # persons still iterating: solve only those
        if ia.size == 0:
            break
        H = rows(Hp, ia) + _bone_hessian(rows(u, ia), rows(length, ia), rows(r, ia), rows(bone_sigma, ia),
                                         rows(bone_ok, ia), curvature=True)
        g = rows(grad, ia)
        pending = np.arange(ia.size)  # positions in ia still looking for a cost-lowering step
        while pending.size:
            ip = ia[pending]
            Hk, gk = (H, g) if pending.size == ia.size else (H[pending], g[pending])
            step = np.linalg.solve(Hk + lam[ip, None, None] * eye, -gk[..., None])[..., 0] * rows(gmask, ip)
            # Decrease the linearised model promises; below the absolute tolerance we are converged.
            promised = -np.einsum("ki,ki->k", gk, step) - 0.5 * np.einsum(
                "ki,ki->k", step, np.matmul(Hk, step[..., None])[..., 0])
            x_new = x[ip] + step
            c_new, g_new, r_new, u_new, l_new = cost_terms(x_new, ip)
            better = c_new <= cost[ip]
            ok = ip[better]
            decrease = cost[ok] - c_new[better]
            rel = decrease / np.maximum(cost[ok], 1e-300)
            x[ok], grad[ok], r[ok], u[ok], length[ok], cost[ok] = (
                x_new[better], g_new[better], r_new[better], u_new[better], l_new[better], c_new[better])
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
    bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_], prior_info: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Marginal joint covariances (K, 19, 3, 3) = blocks of the inverse Gauss–Newton information.

    prior_info: the priors' information (K, 57, 57) when already computed (`_prior_information`).

    Information: Σ_prior⁻¹ on the diagonal blocks plus AᵀA of the whitened range factors (a factor
    between a and b with unit direction u adds u uᵀ/σ² to (a,a), (b,b) and −u uᵀ/σ² to (a,b), (b,a)).
    """
    K = xyz.shape[0]
    zeros = np.zeros_like(bone_sigma)
    r, u, length, _ = _bone_terms(np.nan_to_num(xyz), zeros, bone_sigma, bone_ok)
    Hp = _prior_information(prior_cov, in_graph) if prior_info is None else prior_info
    H = Hp + _bone_hessian(u, length, r, bone_sigma, bone_ok, curvature=False)
    Sigma = np.linalg.inv(H).reshape(K, N_BODY, 3, N_BODY, 3)
    idx = np.arange(N_BODY)
    cov = Sigma[:, idx, :, idx, :].swapaxes(0, 1)
    return np.where(in_graph[..., None, None], cov, np.nan)
