"""Stage 2: weighted DLT triangulation of associated detections, with leave-one-out view rejection
and a per-joint 3D covariance propagated from the 2D keypoint covariances.

Vectorised over clusters (C), views (V) and joints (J). The DLT is solved in its inhomogeneous
form (X̃ = [X, 1]) through the 3×3 normal equations, which lets a view be removed or perturbed
by subtracting its own rows — leave-one-out and every sigma point are cheap rank updates.

Covariance: first-order propagation through the weighted DLT ("linear", default) or the unscented
transform ("unscented", 4 sigma points per view). Against Monte Carlo of the same weighted DLT
(300 joints each, 2000 samples, |log σ/σ_MC| over the principal σ): 16-camera simulation linear
median 0.012 / p90 0.033, UT 0.025 / 0.103 (its sigma points sit √(2V+κ) σ out, where 2D σ of
~100 px make the DLT visibly nonlinear); Shelf linear 0.011 / 0.027, UT 0.013 / 0.030. The linear
one is also cheaper (sim 16×6, one run: 0.6 vs 4.1 ms for the covariance step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

import numba
import numpy as np
from numpy.typing import NDArray

from server.fusion.associate import MIN_JOINT_CONF
from server.fusion.detections import Detections
from server.fusion.smallmat import lu_inv3, lu_solve3
from server.fusion.unscented import UT_KAPPA

# Reference parameters, "Backend: human pose": reprojection outlier gate 0.05 (normalised), drop
# one view (leave-one-out) if that brings the error under 0.9×.
REPROJ_GATE: Final = 0.05
LOO_IMPROVEMENT: Final = 0.9
MIN_VIEWS: Final = 2

CovarianceMethod = Literal["linear", "unscented"]


@dataclass(frozen=True)
class Triangulation:
    """Triangulated COCO joints of C clusters in the world frame.

    xyz_m: (C, 17, 3), NaN where fewer than MIN_VIEWS views remain.
    cov_m2: (C, 17, 3, 3) covariance (NaN where xyz is NaN).
    used: (C, V, 17) views used per joint after leave-one-out.
    reproj_err: (C, 17) mean reprojection error of the used views, normalised units.
    conf: (C, 17) mean 2D confidence of the used views (0 where not triangulated).
    """

    xyz_m: NDArray[np.float64]
    cov_m2: NDArray[np.float64]
    used: NDArray[np.bool_]
    reproj_err: NDArray[np.float64]
    conf: NDArray[np.float64]

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.xyz_m[..., 0])


def gather(
    det: Detections, members: NDArray[np.int64], min_conf: float = MIN_JOINT_CONF
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per cluster and view: xn (C, V, J, 2), weight (C, V, J) (0 = unused), cov (C, V, J, 2, 2)."""
    has = members >= 0
    idx = np.where(has, members, 0)
    xn = det.xn[idx]
    conf = np.where(has[..., None], det.conf[idx], 0.0)
    conf = np.where(conf >= min_conf, conf, 0.0)
    return xn, conf, det.cov_n[idx]


def dlt_rows(xn: NDArray[np.float64], P: NDArray[np.float64]) -> NDArray[np.float64]:
    """DLT rows (C, V, J, ..., 2, 4) for normalised points xn (C, V, J, ..., 2) and P (V, 3, 4)."""
    extra = xn.ndim - 4
    Pv = P.reshape(1, P.shape[0], 1, *([1] * extra), 3, 4)
    x = xn[..., 0, None]
    y = xn[..., 1, None]
    return np.stack([x * Pv[..., 2, :] - Pv[..., 0, :], y * Pv[..., 2, :] - Pv[..., 1, :]], axis=-2)


def normal_terms(
    rows: NDArray[np.float64], conf: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-view normal-equation terms: M (..., 3, 3), r (..., 3) for rows (..., 2, 4), weights (...).

    Row weights w = c / ‖row‖ (reference parameters, "DLT weights").
    """
    w = conf[..., None] / np.linalg.norm(rows, axis=-1)
    wr = rows * w[..., None]
    a = wr[..., :3]
    M = np.matmul(np.swapaxes(a, -1, -2), a)
    r = -np.matmul(np.swapaxes(a, -1, -2), wr[..., 3:4])[..., 0]
    return M, r


def _solve(M: NDArray[np.float64], r: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
    M = np.where(ok[..., None, None], M, np.eye(3))
    X = np.linalg.solve(M, r[..., None])[..., 0]
    return np.where(ok[..., None], X, np.nan)


def project_norm(X: NDArray[np.float64], P: NDArray[np.float64]) -> NDArray[np.float64]:
    """World points X (C, J, 3) into every view -> (C, V, J, 2) normalised (NaN behind a camera)."""
    pc = np.einsum("vab,cjb->cvja", P[:, :, :3], X) + P[None, :, None, :, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(pc[..., 2:3] > 0.01, pc[..., :2] / pc[..., 2:3], np.nan)


def triangulate(
    det: Detections,
    members: NDArray[np.int64],
    min_conf: float = MIN_JOINT_CONF,
    reproj_gate: float = REPROJ_GATE,
    loo_improvement: float = LOO_IMPROVEMENT,
    kappa: float = UT_KAPPA,
    covariance: CovarianceMethod = "linear",
) -> Triangulation:
    """Triangulate every joint of every cluster (members (C, V) detection rows, -1 = none).

    The linear covariance runs compiled (`_linear_kernel`, per cluster and joint: the same DLT,
    leave-one-out rounds and first-order covariance as `triangulate_numpy`, which a test keeps
    equal); the unscented one runs in numpy.
    """
    if covariance != "linear" or members.shape[0] == 0:
        return triangulate_numpy(det, members, min_conf, reproj_gate, loo_improvement, kappa, covariance)
    xn, conf, cov2 = gather(det, members, min_conf)
    X, cov3, used, err, mean_conf = _linear_kernel(
        np.ascontiguousarray(xn), np.ascontiguousarray(conf), np.ascontiguousarray(cov2),
        np.ascontiguousarray(det.P, dtype=np.float64), float(reproj_gate), float(loo_improvement), MIN_VIEWS)
    return Triangulation(xyz_m=X, cov_m2=cov3, used=used, reproj_err=err, conf=mean_conf)


def triangulate_numpy(
    det: Detections,
    members: NDArray[np.int64],
    min_conf: float = MIN_JOINT_CONF,
    reproj_gate: float = REPROJ_GATE,
    loo_improvement: float = LOO_IMPROVEMENT,
    kappa: float = UT_KAPPA,
    covariance: CovarianceMethod = "linear",
) -> Triangulation:
    """`triangulate` vectorised in numpy over clusters, views and joints (both covariances)."""
    C, V = members.shape
    J = det.xn.shape[1]
    if C == 0:
        return Triangulation(np.zeros((0, J, 3)), np.zeros((0, J, 3, 3)), np.zeros((0, V, J), bool),
                             np.zeros((0, J)), np.zeros((0, J)))
    xn, conf, cov2 = gather(det, members, min_conf)
    P = det.P
    Mv, rv = normal_terms(dlt_rows(xn, P), conf)  # (C, V, J, 3, 3), (C, V, J, 3)
    used = conf > 0
    M, r = Mv.sum(axis=1), rv.sum(axis=1)
    n_views = used.sum(axis=1)
    X = _solve(M, r, n_views >= MIN_VIEWS)
    err = np.linalg.norm(project_norm(X, P) - xn, axis=-1)  # (C, V, J)

    def mean_err(e: NDArray[np.float64], u: NDArray[np.bool_]) -> NDArray[np.float64]:
        return np.where(u, e, 0.0).sum(axis=-2) / np.maximum(u.sum(axis=-2), 1)

    for _ in range(max(V - MIN_VIEWS, 0)):
        e = mean_err(err, used)
        bad = (e > reproj_gate) & (n_views > MIN_VIEWS)
        if not np.any(bad):
            break
        # Solve without each view v: (C, V_removed, J, 3).
        left = n_views[:, None, :] - used.astype(np.int64)  # views left after removing each one
        X_loo = _solve(M[:, None] - Mv, r[:, None] - rv, left >= MIN_VIEWS)
        pc = np.einsum("vab,cwjb->cwvja", P[:, :, :3], X_loo) + P[None, None, :, None, :, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = np.where(pc[..., 2:3] > 0.01, pc[..., :2] / pc[..., 2:3], np.nan)
        e_loo_all = np.linalg.norm(proj - xn[:, None], axis=-1)  # (C, W, V, J)
        u_loo = used[:, None] & ~np.eye(V, dtype=bool)[None, :, :, None]
        e_loo = np.where(u_loo, e_loo_all, 0.0).sum(axis=2) / np.maximum(u_loo.sum(axis=2), 1)
        e_loo = np.where(used & np.isfinite(e_loo), e_loo, np.inf)  # (C, W, J)
        best = np.argmin(e_loo, axis=1)  # (C, J)
        best_e = np.take_along_axis(e_loo, best[:, None], axis=1)[:, 0]
        drop = bad & (best_e < loo_improvement * e)
        if not np.any(drop):
            break
        drop_mask = drop[:, None, :] & (np.arange(V)[None, :, None] == best[:, None, :])
        used &= ~drop_mask
        conf = np.where(used, conf, 0.0)
        Mv = np.where(used[..., None, None], Mv, 0.0)
        rv = np.where(used[..., None], rv, 0.0)
        M, r = Mv.sum(axis=1), rv.sum(axis=1)
        n_views = used.sum(axis=1)
        X = _solve(M, r, n_views >= MIN_VIEWS)
        err = np.linalg.norm(project_norm(X, P) - xn, axis=-1)

    if covariance == "linear":
        cov3 = _linearised_covariance(xn, conf, cov2, P, M, X)
    else:
        cov3 = _unscented_covariance(xn, conf, cov2, P, Mv, rv, X, kappa)
    ok = n_views >= MIN_VIEWS
    mean_conf = np.where(ok, conf.sum(axis=1) / np.maximum(n_views, 1), 0.0)
    return Triangulation(xyz_m=X, cov_m2=np.where(ok[..., None, None], cov3, np.nan), used=used,
                         reproj_err=np.where(ok, mean_err(err, used), np.nan), conf=mean_conf)


def _unscented_covariance(
    xn: NDArray[np.float64], conf: NDArray[np.float64], cov2: NDArray[np.float64], P: NDArray[np.float64],
    Mv: NDArray[np.float64], rv: NDArray[np.float64], X0: NDArray[np.float64], kappa: float,
) -> NDArray[np.float64]:
    """UT of the stacked 2D measurements of the used views through the weighted DLT -> (C, J, 3, 3).

    The 2D covariances are independent across views, so the sigma points perturb one view at a
    time: 4 per used view (± each column of its scaled Cholesky factor) plus the mean. Each is a
    rank update of the normal equations.
    """
    used = conf > 0
    n_eff = 2.0 * used.sum(axis=1)  # (C, J)
    scale = np.sqrt(n_eff + kappa)  # (C, J)
    L = np.linalg.cholesky(cov2 + 1e-18 * np.eye(2))  # (C, V, J, 2, 2)
    cols = np.swapaxes(L, -1, -2) * scale[:, None, :, None, None]  # (C, V, J, k, 2)
    pert = np.concatenate([cols, -cols], axis=-2)  # (C, V, J, 4, 2)
    x_s = xn[..., None, :] + pert
    Ms, rs = normal_terms(dlt_rows(x_s, P), conf[..., None])  # (C, V, J, 4, 3, 3)
    M = Mv.sum(axis=1)[:, None, :, None] - Mv[..., None, :, :] + Ms
    r = rv.sum(axis=1)[:, None, :, None] - rv[..., None, :] + rs
    ok = (n_eff >= 2 * MIN_VIEWS)[:, None, :, None] & used[..., None]
    Xs = _solve(M, r, np.broadcast_to(ok, M.shape[:-2]))  # (C, V, J, 4, 3)
    w0 = kappa / (n_eff + kappa)  # (C, J)
    wi = np.where(ok, (0.5 / (n_eff + kappa))[:, None, :, None], 0.0)
    Xs = np.where(ok[..., None], Xs, 0.0)
    C, V, J = wi.shape[:3]
    wi = np.broadcast_to(wi, Xs.shape[:-1])
    ok = np.broadcast_to(ok, Xs.shape[:-1])
    # sigma points as (C, J, 4V) rows for matrix products
    Xs_f = np.moveaxis(Xs, 1, 2).reshape(C, J, 4 * V, 3)
    wi_f = np.moveaxis(wi, 1, 2).reshape(C, J, 4 * V)
    mean = w0[..., None] * X0 + np.matmul(wi_f[..., None, :], Xs_f)[..., 0, :]
    d0 = X0 - mean
    ok_f = np.moveaxis(ok, 1, 2).reshape(C, J, 4 * V)
    ds = np.where(ok_f[..., None], Xs_f - mean[:, :, None, :], 0.0)  # (C, J, 4V, 3)
    return (w0[..., None, None] * d0[..., :, None] * d0[..., None, :]
            + np.matmul(np.swapaxes(ds * wi_f[..., None], -1, -2), ds))


def _linearised_covariance(
    xn: NDArray[np.float64], conf: NDArray[np.float64], cov2: NDArray[np.float64], P: NDArray[np.float64],
    M: NDArray[np.float64], X: NDArray[np.float64],
) -> NDArray[np.float64]:
    """First-order propagation of the 2D covariances through the weighted DLT -> (C, J, 3, 3).

    The solution X of F(X, x) = Σ_i w_i² a_i (a_i · X̃) = 0 (rows a_i = x p₂ − p₀, y p₂ − p₁ of each
    view, w_i = c/‖a_i‖) moves with a view's point by dX/dx_v = −M⁻¹ ∂F/∂x_v, and
    Σ_X = M⁻¹ (Σ_v G_v Σ_v G_vᵀ) M⁻¹ with G_v = ∂F/∂x_v (3×2): column i is
    w_i² [a_i z + p₂ s_i − 2 (a_i · p₂)/‖a_i‖² s_i a_i] (first 3 entries), z = p₂ · X̃, s_i = a_i · X̃.
    """
    p2 = P[None, :, None, 2, :]  # (1, V, 1, 4)
    rows = dlt_rows(xn, P)  # (C, V, J, 2, 4)
    Xh = np.concatenate([X, np.ones((*X.shape[:-1], 1))], axis=-1)[:, None, :, None, :]  # (C, 1, J, 1, 4)
    s = np.sum(rows * Xh, axis=-1)  # (C, V, J, 2) residuals
    z = np.sum(p2 * Xh[..., 0, :], axis=-1)[..., None]  # (C, V, J, 1)
    n2 = np.sum(rows * rows, axis=-1)
    w2 = conf[..., None] ** 2 / n2
    ap2 = np.sum(rows * p2[..., None, :], axis=-1)
    a = rows[..., :3]
    G = w2[..., None] * (a * (z - 2.0 * ap2 / n2 * s)[..., None] + p2[..., None, :3] * s[..., None])  # (C,V,J,2,3)
    S = np.matmul(np.swapaxes(G, -1, -2), np.matmul(cov2, G)).sum(axis=1)  # (C, J, 3, 3)
    ok = np.isfinite(X[..., 0])
    Minv = np.linalg.inv(np.where(ok[..., None, None], M, np.eye(3)))
    return Minv @ S @ Minv


@numba.njit(cache=True)
def _reproj_error(X: NDArray[np.float64], P: NDArray[np.float64], x: NDArray[np.float64]) -> float:
    """‖project(X) − x‖ in normalised units for one view (NaN when X is behind it)."""
    z = P[2, 0] * X[0] + P[2, 1] * X[1] + P[2, 2] * X[2] + P[2, 3]
    if not z > 0.01:
        return np.nan
    du = (P[0, 0] * X[0] + P[0, 1] * X[1] + P[0, 2] * X[2] + P[0, 3]) / z - x[0]
    dv = (P[1, 0] * X[0] + P[1, 1] * X[1] + P[1, 2] * X[2] + P[1, 3]) / z - x[1]
    return np.sqrt(du * du + dv * dv)


@numba.njit("Tuple((float64[:, :, ::1], float64[:, :, :, ::1], boolean[:, :, ::1], float64[:, ::1], "
            "float64[:, ::1]))(float64[:, :, :, ::1], float64[:, :, ::1], float64[:, :, :, :, ::1], "
            "float64[:, :, ::1], float64, float64, int64)", cache=True)
def _linear_kernel(
    xn: NDArray[np.float64], conf: NDArray[np.float64], cov2: NDArray[np.float64], P: NDArray[np.float64],
    reproj_gate: float, loo_improvement: float, min_views: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """Per cluster and joint of xn (C, V, J, 2), weights conf (C, V, J) (0 = unused), covariances
    cov2 (C, V, J, 2, 2) and P (V, 3, 4): X (C, J, 3), cov (C, J, 3, 3), used (C, V, J), mean
    reprojection error (C, J) and mean confidence (C, J), as `triangulate_numpy` with "linear".

    Leave-one-out per joint: while the used views' mean error exceeds the gate (and more than
    min_views remain), drop the view whose removal gives the lowest mean error over the others, if
    that is below loo_improvement × the error — at most V − min_views times. (The numpy version
    does these rounds for all joints at once; a joint that drops nothing keeps its state, so the
    rounds are independent per joint.)
    """
    C, V, J = conf.shape
    X = np.full((C, J, 3), np.nan)
    cov = np.full((C, J, 3, 3), np.nan)
    used = conf > 0
    err = np.full((C, J), np.nan)
    mean_conf = np.zeros((C, J))
    Mv = np.zeros((V, 3, 3))
    rv = np.zeros((V, 3))
    rows = np.zeros((V, 2, 4))
    M = np.zeros((3, 3))
    r = np.zeros(3)
    x = np.zeros(3)
    x_loo = np.zeros(3)
    M_w = np.zeros((3, 3))
    r_w = np.zeros(3)
    e_view = np.zeros(V)
    for c in range(C):
        for j in range(J):
            # per-view normal terms, rows weighted by c / ‖row‖ (normal_terms)
            for v in range(V):
                for q in range(2):
                    xq = xn[c, v, j, q]
                    for k in range(4):
                        rows[v, q, k] = xq * P[v, 2, k] - P[v, q, k]
                for a in range(3):
                    rv[v, a] = 0.0
                    for b in range(3):
                        Mv[v, a, b] = 0.0
                for q in range(2):
                    nrm = np.sqrt(rows[v, q, 0] ** 2 + rows[v, q, 1] ** 2 + rows[v, q, 2] ** 2 + rows[v, q, 3] ** 2)
                    w = conf[c, v, j] / nrm
                    for a in range(3):
                        wa = rows[v, q, a] * w
                        for b in range(3):
                            Mv[v, a, b] += wa * (rows[v, q, b] * w)
                        rv[v, a] -= wa * (rows[v, q, 3] * w)
            n_views = 0
            for v in range(V):
                n_views += used[c, v, j]
            rounds = max(V - min_views, 0)
            for it in range(rounds + 1):
                M[:] = 0.0
                r[:] = 0.0
                for v in range(V):
                    if used[c, v, j]:
                        M += Mv[v]
                        r += rv[v]
                if n_views < min_views:
                    break
                lu_solve3(M, r, x)
                e_sum, e_n = 0.0, 0
                for v in range(V):
                    e_view[v] = _reproj_error(x, P[v], xn[c, v, j])
                    if used[c, v, j]:
                        e_sum += e_view[v]
                        e_n += 1
                e = e_sum / max(e_n, 1)
                if it == rounds or not (e > reproj_gate and n_views > min_views):
                    break
                best_w, best_e = -1, np.inf
                for w in range(V):  # solve without view w
                    if not used[c, w, j] or n_views - 1 < min_views:
                        continue
                    for a in range(3):
                        r_w[a] = r[a] - rv[w, a]
                        for b in range(3):
                            M_w[a, b] = M[a, b] - Mv[w, a, b]
                    lu_solve3(M_w, r_w, x_loo)
                    s, n = 0.0, 0
                    for v in range(V):
                        if used[c, v, j] and v != w:
                            s += _reproj_error(x_loo, P[v], xn[c, v, j])
                            n += 1
                    e_w = s / max(n, 1)
                    if np.isfinite(e_w) and e_w < best_e:
                        best_w, best_e = w, e_w
                if not (best_e < loo_improvement * e):
                    break
                used[c, best_w, j] = False
                n_views -= 1
            if n_views < min_views:
                continue
            X[c, j] = x
            e_sum, csum = 0.0, 0.0
            for v in range(V):
                if used[c, v, j]:
                    e_sum += e_view[v]
                    csum += conf[c, v, j]
            err[c, j] = e_sum / n_views
            mean_conf[c, j] = csum / n_views
            # first-order covariance (_linearised_covariance): Σ = M⁻¹ (Σ_v G_v Σ_v G_vᵀ) M⁻¹
            S = np.zeros((3, 3))
            for v in range(V):
                if not used[c, v, j]:
                    continue
                z = P[v, 2, 0] * x[0] + P[v, 2, 1] * x[1] + P[v, 2, 2] * x[2] + P[v, 2, 3]
                G = np.zeros((2, 3))
                for q in range(2):
                    sq = rows[v, q, 0] * x[0] + rows[v, q, 1] * x[1] + rows[v, q, 2] * x[2] + rows[v, q, 3]
                    n2 = rows[v, q, 0] ** 2 + rows[v, q, 1] ** 2 + rows[v, q, 2] ** 2 + rows[v, q, 3] ** 2
                    ap2 = (rows[v, q, 0] * P[v, 2, 0] + rows[v, q, 1] * P[v, 2, 1] + rows[v, q, 2] * P[v, 2, 2]
                           + rows[v, q, 3] * P[v, 2, 3])
                    w2 = conf[c, v, j] ** 2 / n2
                    f = z - 2.0 * ap2 / n2 * sq
                    for a in range(3):
                        G[q, a] = w2 * (rows[v, q, a] * f + P[v, 2, a] * sq)
                for a in range(3):
                    for b in range(3):
                        acc = 0.0
                        for q in range(2):
                            for t in range(2):
                                acc += G[q, a] * cov2[c, v, j, q, t] * G[t, b]
                        S[a, b] += acc
            Minv = np.zeros((3, 3))
            lu_inv3(M, Minv)
            for a in range(3):  # Minv S Minv
                for b in range(3):
                    acc = 0.0
                    for k in range(3):
                        MS = 0.0
                        for q in range(3):
                            MS += Minv[a, q] * S[q, k]
                        acc += MS * Minv[k, b]
                    cov[c, j, a, b] = acc
    return X, cov, used, err, mean_conf
