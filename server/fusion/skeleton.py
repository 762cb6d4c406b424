"""Stage 3: skeleton refinement — one GTSAM factor graph over the 19 body joints of every person.

Unary Gaussian priors come from the triangulated joints and their UT covariances (floored);
joints without a measurement take the track's prediction as their prior and are flagged as not
measured. Bone-length factors (GTSAM's C++ RangeFactor between two Point3s) use the table in
api.joints.BONES or a person's own running estimate. All persons go into one graph (they do not
interact), so Levenberg–Marquardt runs once per frameset; marginal covariances come from the
Gauss–Newton information matrix at the solution (much cheaper than gtsam.Marginals from Python).

Two solvers for the same graph: `gtsam` (LevenbergMarquardtOptimizer over PriorFactorPoint3 and
RangeFactor3) and `numpy` (the name kept for settings; compiled with numba), the same factors and
LM per person, whose step also keeps the curvature of stretched bones (Newton instead of
Gauss–Newton there). Same optimum (a test keeps them equal); measured on Shelf 300–450 (2–3
persons), refine() CPU median 1.4 vs 1.6 ms, p95 2.5 vs 5.9 ms — on limbs measured several σ too
long Gauss–Newton crawls (20+ iterations). `numpy` is the default for that tail.

The bones form a tree, so the information matrix is block-tridiagonal along it: every LM step and
the marginals are one elimination leaves first over 3×3 blocks (blocktree.py) instead of a dense
57×57 solve and inverse per person. Same iterates as the dense numpy LM it replaces (Shelf 300–600
offline, 301 framesets: joints and marginals equal to 2e-16 m / 2e-14 relative); refine() CPU per
frameset 1.09 → 0.15 ms (same process, best of 5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

import gtsam
import numba
import numpy as np
from numpy.typing import NDArray

from api.joints import BONE_MEAN_M, BONE_PAIRS, BONE_SIGMA_M, N_BODY, PELVIS, coco_to_body
from server.fusion.blocktree import block_tree, tree_factor, tree_marginals, tree_solve
from server.fusion.smallmat import lu_inv3

# The UT covariance only reflects keypoint noise; calibration error and the mismatch between a
# 2D keypoint and a 3D joint centre are not in it. (1.5 cm)² per axis keeps the priors honest.
MEASUREMENT_COV_FLOOR_M2: Final = 0.015**2
# A prediction used as the prior of an unmeasured joint is never trusted more than (3 cm)².
PREDICTION_COV_FLOOR_M2: Final = 0.03**2
# A prediction farther than this from a fresh measurement (a wrong or stale track) is a poor LM start.
FAR_PREDICTION_M: Final = 0.3
# LM stopping: the problem is nearly linear near the triangulation; a handful of iterations do.
LM_MAX_ITERATIONS: Final = 10
LM_RELATIVE_TOL: Final = 1e-4
# GTSAM's LevenbergMarquardtParams defaults, reproduced by the numpy solver.
LM_LAMBDA_INITIAL: Final = 1e-5
LM_LAMBDA_FACTOR: Final = 10.0
# λ at which a person's LM gives up looking for a cost-lowering step.
LM_LAMBDA_MAX: Final = 1e5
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

    c = np.ascontiguousarray
    prior_xyz, prior_cov, init, info, bone_ok = _graph_priors(
        c(inp.xyz_m, np.float64), c(inp.cov_m2, np.float64), c(inp.pred_xyz_m, np.float64),
        c(inp.pred_cov_m2, np.float64), BONE_PAIRS, MEASUREMENT_COV_FLOOR_M2, PREDICTION_COV_FLOOR_M2,
        FAR_PREDICTION_M)
    if solver == "gtsam":
        xyz = _solve_gtsam(prior_xyz, prior_cov, in_graph, inp.bone_mean_m, inp.bone_sigma_m, bone_ok, init,
                           relative_tol, absolute_tol)
    else:
        xyz = _solve_compiled(prior_xyz, info, in_graph, inp.bone_mean_m, inp.bone_sigma_m, bone_ok, init,
                           relative_tol, absolute_tol)
    # joints outside the graph are 0 in the solution (as nan_to_num makes them for marginal_covariances)
    cov = _marginal_kernel(c(np.where(in_graph[..., None], xyz, 0.0)), info, BONE_PAIRS,
                           c(bone_ok / inp.bone_sigma_m, np.float64), _TREE.parent, _TREE.edge, _TREE.order)
    cov = np.where(in_graph[..., None, None], cov, np.nan)
    xyz = np.where(in_graph[..., None], xyz, np.nan)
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


# The bones form a tree (pelvis at the root): the graph's information matrix is block-tridiagonal
# along it, solved and inverted by elimination leaves first (blocktree.py).
_TREE: Final = block_tree(BONE_PAIRS, N_BODY, root=PELVIS)


def _prior_information(prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_]) -> NDArray[np.float64]:
    """The priors' information blocks (K, 19, 3, 3); identity for joints outside the graph."""
    return np.where(in_graph[..., None, None], np.linalg.inv(prior_cov), np.eye(3))


@numba.njit(cache=True)
def _bone_state(
    x: NDArray[np.float64], pairs: NDArray[np.int64], bone_mean: NDArray[np.float64], okf: NDArray[np.float64],
    r: NDArray[np.float64], u: NDArray[np.float64], length: NDArray[np.float64],
) -> None:
    """One person's whitened range residuals r (18,) = (‖x_a − x_b‖ − mean)/σ (0 for absent bones:
    okf = 1/σ there, else 0), unit directions u (18, 3) b→a and lengths (18,), written in place."""
    for b in range(pairs.shape[0]):
        ja, jb = pairs[b, 0], pairs[b, 1]
        d0, d1, d2 = x[ja, 0] - x[jb, 0], x[ja, 1] - x[jb, 1], x[ja, 2] - x[jb, 2]
        n = max(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-9)
        length[b] = n
        u[b, 0], u[b, 1], u[b, 2] = d0 / n, d1 / n, d2 / n
        r[b] = (n - bone_mean[b]) * okf[b]


@numba.njit(cache=True)
def _cost_terms(
    x: NDArray[np.float64], mu: NDArray[np.float64], info: NDArray[np.float64], in_graph: NDArray[np.bool_],
    pairs: NDArray[np.int64], bone_mean: NDArray[np.float64], okf: NDArray[np.float64],
    r: NDArray[np.float64], u: NDArray[np.float64], length: NDArray[np.float64], grad: NDArray[np.float64],
) -> float:
    """One person's cost ½(eᵀ Σ⁻¹ e + Σ r²) at x (19, 3), e = x − prior on the graph's joints; the
    gradient (19, 3) and bone terms are written in place (∂r/∂x_a = uᵀ/σ, ∂r/∂x_b = −uᵀ/σ)."""
    cost = 0.0
    for j in range(x.shape[0]):
        for i in range(3):
            grad[j, i] = 0.0
        if in_graph[j]:
            e0, e1, e2 = x[j, 0] - mu[j, 0], x[j, 1] - mu[j, 1], x[j, 2] - mu[j, 2]
            for i in range(3):
                he = info[j, i, 0] * e0 + info[j, i, 1] * e1 + info[j, i, 2] * e2
                grad[j, i] = he
                cost += (e0 if i == 0 else e1 if i == 1 else e2) * he
    _bone_state(x, pairs, bone_mean, okf, r, u, length)
    for b in range(pairs.shape[0]):
        cost += r[b] * r[b]
        f = r[b] * okf[b]
        for i in range(3):
            grad[pairs[b, 0], i] += u[b, i] * f
            grad[pairs[b, 1], i] -= u[b, i] * f
    return 0.5 * cost


@numba.njit(cache=True)
def _bone_blocks(
    u: NDArray[np.float64], length: NDArray[np.float64], r: NDArray[np.float64], okf: NDArray[np.float64],
    curvature: bool, G: NDArray[np.float64],
) -> None:
    """Hessian blocks G (18, 3, 3) of the range factors' ½Σr², in place: Gauss–Newton u uᵀ/σ² per bone,
    plus (with `curvature`) the second-order term r ∇²r = r/(d σ) (I − u uᵀ) of stretched bones (r > 0).

    Gauss–Newton drops the second-order term, which makes it crawl (linear convergence) when a limb
    is measured several σ too long — common on Shelf. Adding it where r > 0 (there it is PSD)
    restores Newton's quadratic convergence; the optimum is unchanged. A bone's block enters the
    Hessian with + at (a, a) and (b, b) and − at (a, b), (b, a).
    """
    for b in range(u.shape[0]):
        w = okf[b] * okf[b]
        c = r[b] * okf[b] / length[b] if curvature and r[b] > 0 else 0.0
        for i in range(3):
            for j in range(3):
                uu = u[b, i] * u[b, j]
                G[b, i, j] = uu * w + c * ((1.0 if i == j else 0.0) - uu)


@numba.njit(cache=True)
def _tree_system(
    info: NDArray[np.float64], G: NDArray[np.float64], pairs: NDArray[np.int64], edge: NDArray[np.int64],
    diag: NDArray[np.float64], off: NDArray[np.float64],
) -> None:
    """The Hessian info + Σ bones as tree blocks, in place: diag (19, 3, 3), off[c] = H[parent(c), c]
    (19, 3, 3) = −G of the bone to the parent."""
    diag[:] = info
    for b in range(pairs.shape[0]):
        diag[pairs[b, 0]] += G[b]
        diag[pairs[b, 1]] += G[b]
    for c in range(edge.shape[0]):
        if edge[c] >= 0:
            off[c] = -G[edge[c]]


@numba.njit(cache=True)
def _tree_matvec(
    diag: NDArray[np.float64], off: NDArray[np.float64], parent: NDArray[np.int64], v: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """out = H v (19, 3) for the tree blocks of `_tree_system`, in place."""
    for j in range(v.shape[0]):
        for i in range(3):
            out[j, i] = diag[j, i, 0] * v[j, 0] + diag[j, i, 1] * v[j, 1] + diag[j, i, 2] * v[j, 2]
    for c in range(v.shape[0]):
        p = parent[c]
        if p >= 0:
            for i in range(3):
                out[p, i] += off[c, i, 0] * v[c, 0] + off[c, i, 1] * v[c, 1] + off[c, i, 2] * v[c, 2]
                out[c, i] += off[c, 0, i] * v[p, 0] + off[c, 1, i] * v[p, 1] + off[c, 2, i] * v[p, 2]


@numba.njit("float64[:, :, ::1](float64[:, :, ::1], float64[:, :, :, ::1], boolean[:, ::1], int64[:, ::1], "
            "float64[:, ::1], float64[:, ::1], float64[:, :, ::1], int64[::1], int64[::1], int64[::1], "
            "float64, float64, int64, float64, float64, float64)", cache=True)
def _lm_kernel(
    mu: NDArray[np.float64], info: NDArray[np.float64], in_graph: NDArray[np.bool_], pairs: NDArray[np.int64],
    bone_mean: NDArray[np.float64], okf: NDArray[np.float64], init: NDArray[np.float64],
    parent: NDArray[np.int64], edge: NDArray[np.int64], order: NDArray[np.int64],
    relative_tol: float, absolute_tol: float, max_iterations: int, lambda_initial: float,
    lambda_factor: float, lambda_max: float,
) -> NDArray[np.float64]:
    """Levenberg–Marquardt per person (K of them) with GTSAM's schedule: x (K, 19, 3) from init."""
    K, n = mu.shape[0], mu.shape[1]
    nb = pairs.shape[0]
    out = init.copy()
    r, u, length, grad = np.empty(nb), np.empty((nb, 3)), np.empty(nb), np.empty((n, 3))
    r2, u2, length2, grad2 = np.empty(nb), np.empty((nb, 3)), np.empty(nb), np.empty((n, 3))
    G = np.empty((nb, 3, 3))
    H_diag, damped, off = np.empty((n, 3, 3)), np.empty((n, 3, 3)), np.zeros((n, 3, 3))
    x_new, Hs = np.empty((n, 3)), np.empty((n, 3))
    for k in range(K):
        x = out[k]
        lam = lambda_initial
        cost = _cost_terms(x, mu[k], info[k], in_graph[k], pairs, bone_mean[k], okf[k], r, u, length, grad)
        for _ in range(max_iterations):
            _bone_blocks(u, length, r, okf[k], True, G)
            _tree_system(info[k], G, pairs, edge, H_diag, off)
            active = True
            while True:
                damped[:] = H_diag
                for j in range(n):
                    for i in range(3):
                        damped[j, i, i] += lam
                a_inv, W = tree_factor(parent, order, damped, off)
                step = tree_solve(parent, order, off, a_inv, W, -grad)
                for j in range(n):
                    if not in_graph[k, j]:
                        step[j] = 0.0
                # Decrease the linearised (undamped) model promises; below the absolute tolerance we
                # are converged.
                _tree_matvec(H_diag, off, parent, step, Hs)
                g_step, s_h_s = 0.0, 0.0
                for j in range(n):
                    for i in range(3):
                        g_step += grad[j, i] * step[j, i]
                        s_h_s += step[j, i] * Hs[j, i]
                promised = -g_step - 0.5 * s_h_s
                for j in range(n):
                    for i in range(3):
                        x_new[j, i] = x[j, i] + step[j, i]
                c_new = _cost_terms(x_new, mu[k], info[k], in_graph[k], pairs, bone_mean[k], okf[k], r2, u2,
                                    length2, grad2)
                if c_new <= cost:
                    decrease = cost - c_new
                    rel = decrease / max(cost, 1e-300)
                    x[:] = x_new
                    r, r2 = r2, r
                    u, u2 = u2, u
                    length, length2 = length2, length
                    grad, grad2 = grad2, grad
                    cost = c_new
                    lam /= lambda_factor
                    active = rel > relative_tol and decrease > absolute_tol
                    break
                lam *= lambda_factor
                if lam >= lambda_max or promised <= absolute_tol:
                    active = False
                    break
            if not active:
                break
    return out


@numba.njit("float64[:, :, :, ::1](float64[:, :, ::1], float64[:, :, :, ::1], int64[:, ::1], float64[:, ::1], "
            "int64[::1], int64[::1], int64[::1])", cache=True)
def _marginal_kernel(
    xyz: NDArray[np.float64], info: NDArray[np.float64], pairs: NDArray[np.int64], okf: NDArray[np.float64],
    parent: NDArray[np.int64], edge: NDArray[np.int64], order: NDArray[np.int64],
) -> NDArray[np.float64]:
    """Diagonal blocks (K, 19, 3, 3) of the inverse Gauss–Newton information at xyz (K, 19, 3)."""
    K, n = xyz.shape[0], xyz.shape[1]
    nb = pairs.shape[0]
    out = np.empty((K, n, 3, 3))
    r, u, length = np.empty(nb), np.empty((nb, 3)), np.empty(nb)
    zeros = np.zeros(nb)
    G = np.empty((nb, 3, 3))
    diag, off = np.empty((n, 3, 3)), np.zeros((n, 3, 3))
    for k in range(K):
        _bone_state(xyz[k], pairs, zeros, okf[k], r, u, length)
        _bone_blocks(u, length, r, okf[k], False, G)
        _tree_system(info[k], G, pairs, edge, diag, off)
        a_inv, W = tree_factor(parent, order, diag, off)
        out[k] = tree_marginals(parent, order, a_inv, W)
    return out


def _solve_compiled(
    prior_xyz: NDArray[np.float64], info: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_mean: NDArray[np.float64], bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_],
    init: NDArray[np.float64], relative_tol: float, absolute_tol: float,
) -> NDArray[np.float64]:
    """Levenberg–Marquardt on the same graph, per person (λ per person, as GTSAM's), compiled.

    Differs from GTSAM's only in the step: the curvature of stretched bones is kept (see
    _bone_blocks), so it takes fewer iterations to the same optimum. info: (K, 19, 3, 3) the priors'
    information (`_prior_information`). Each step solves the damped system along the bone tree
    (blocktree.py) instead of a dense 57×57 solve.
    """
    c = np.ascontiguousarray
    return _lm_kernel(c(prior_xyz, np.float64), c(info, np.float64), c(in_graph, np.bool_), BONE_PAIRS,
                      c(bone_mean, np.float64), c(bone_ok / bone_sigma, np.float64), c(init, np.float64),
                      _TREE.parent, _TREE.edge, _TREE.order, float(relative_tol), float(absolute_tol),
                      LM_MAX_ITERATIONS, LM_LAMBDA_INITIAL, LM_LAMBDA_FACTOR, LM_LAMBDA_MAX)


def marginal_covariances(
    xyz: NDArray[np.float64], prior_cov: NDArray[np.float64], in_graph: NDArray[np.bool_],
    bone_sigma: NDArray[np.float64], bone_ok: NDArray[np.bool_], prior_info: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Marginal joint covariances (K, 19, 3, 3) = blocks of the inverse Gauss–Newton information.

    prior_info: the priors' information blocks (K, 19, 3, 3) when already computed (`_prior_information`).

    Information: Σ_prior⁻¹ on the diagonal blocks plus AᵀA of the whitened range factors (a factor
    between a and b with unit direction u adds u uᵀ/σ² to (a,a), (b,b) and −u uᵀ/σ² to (a,b), (b,a)).
    """
    info = _prior_information(prior_cov, in_graph) if prior_info is None else prior_info
    c = np.ascontiguousarray
    cov = _marginal_kernel(c(np.nan_to_num(xyz), np.float64), c(info, np.float64), BONE_PAIRS,
                           c(bone_ok / bone_sigma, np.float64), _TREE.parent, _TREE.edge, _TREE.order)
    return np.where(in_graph[..., None, None], cov, np.nan)


@numba.njit("Tuple((float64[:, :, ::1], float64[:, :, :, ::1], float64[:, :, ::1], float64[:, :, :, ::1], "
            "boolean[:, ::1]))(float64[:, :, ::1], float64[:, :, :, ::1], float64[:, :, ::1], float64[:, :, :, ::1], "
            "int64[:, ::1], float64, float64, float64)", cache=True)
def _graph_priors(
    xyz: NDArray[np.float64], cov: NDArray[np.float64], pred_xyz: NDArray[np.float64], pred_cov: NDArray[np.float64],
    pairs: NDArray[np.int64], meas_floor_m2: float, pred_floor_m2: float, far_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The graph of K persons (SkeletonInput arrays): prior means (K, 19, 3) and covariances
    (K, 19, 3, 3) — the measurement with its floor, else the prediction with its floor (0 and I
    outside the graph) — the LM start (K, 19, 3) (the prediction unless it is far from a measurement;
    0 outside), the priors' information (K, 19, 3, 3) (I outside) and the bones in the graph (K, 18)."""
    K, J = xyz.shape[0], xyz.shape[1]
    prior_xyz = np.zeros((K, J, 3))
    prior_cov = np.zeros((K, J, 3, 3))
    init = np.zeros((K, J, 3))
    info = np.zeros((K, J, 3, 3))
    in_graph = np.zeros((K, J), dtype=np.bool_)
    for k in range(K):
        for j in range(J):
            measured = np.isfinite(xyz[k, j, 0])
            predicted = np.isfinite(pred_xyz[k, j, 0])
            in_graph[k, j] = measured or predicted
            if not (measured or predicted):
                for a in range(3):
                    prior_cov[k, j, a, a] = 1.0
                    info[k, j, a, a] = 1.0
                continue
            src, src_cov, floor = (xyz, cov, meas_floor_m2) if measured else (pred_xyz, pred_cov, pred_floor_m2)
            for a in range(3):
                prior_xyz[k, j, a] = src[k, j, a]
                for b in range(3):
                    prior_cov[k, j, a, b] = src_cov[k, j, a, b] + (floor if a == b else 0.0)
            far = False
            if measured and predicted:
                d0, d1, d2 = (pred_xyz[k, j, 0] - xyz[k, j, 0], pred_xyz[k, j, 1] - xyz[k, j, 1],
                              pred_xyz[k, j, 2] - xyz[k, j, 2])
                far = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) > far_m
            start = pred_xyz if predicted and not far else xyz
            for a in range(3):
                init[k, j, a] = start[k, j, a]
            lu_inv3(prior_cov[k, j], info[k, j])
    bone_ok = np.empty((K, pairs.shape[0]), dtype=np.bool_)
    for k in range(K):
        for b in range(pairs.shape[0]):
            bone_ok[k, b] = in_graph[k, pairs[b, 0]] and in_graph[k, pairs[b, 1]]
    return prior_xyz, prior_cov, init, info, bone_ok
