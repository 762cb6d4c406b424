"""Stage 5: per-camera Kalman filter on SE(3) and the scale that matches the initial guess.

The filter state of camera c is (T̂_world_camera[c], P[c]) with P the 6×6 covariance of the right
tangent perturbation xi = [ω, v] (lie.py). Each optimisation cycle is a measurement: the cycle's
pose and its GTSAM marginal covariance. Constants: reference parameters, "Calibration / filter".
The initial σ (0.025 m / 1°) stays the reference's. Optionally (settings.inflation_max > 1) a camera
whose cycle lands many σ away has its covariance inflated (consistency_inflation). Measured on the
simulated lab, 0.50 m / 20°, 180 s: seeds 0, 1, 3 reach 0.23 / 0.12 / 0.15 m and < 1° with it (0.35 /
0.30 m and 5–6° without), but seeds 2, 4, 5 run away to 0.6–1.1 m — so it is off by default.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from server.calibration.lie import se3_exp, se3_log

# Reference parameters, "Calibration / filter": initial σ 0.025 m / 1.0°, process noise 0.00125 m /
# 0.05° per cycle.
INITIAL_SIGMA_M: Final = 0.025
INITIAL_SIGMA_DEG: Final = 1.0
PROCESS_SIGMA_M: Final = 0.00125
PROCESS_SIGMA_DEG: Final = 0.05
# χ² 99 % quantiles for 0..6 degrees of freedom (index = dof; 0 unused).
CHI2_99: Final = np.array([np.inf, 6.635, 9.210, 11.345, 13.277, 15.086, 16.812])


def pose_covariance(sigma_m: float, sigma_deg: float) -> NDArray[np.float64]:
    """Diagonal 6×6 covariance in [ω, v] order from isotropic σ (m, degrees)."""
    return np.diag([np.radians(sigma_deg) ** 2] * 3 + [sigma_m**2] * 3)


def kalman_correct(
    T_pred: NDArray[np.float64], P_pred: NDArray[np.float64], nu: NDArray[np.float64], R: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Kalman update of C camera filters given the innovation in each estimate's tangent space.

    T_pred: (C, 4, 4) T_world_camera; P_pred: (C, 6, 6) predicted covariance; nu: (C, 6) measured
    pose ⊖ estimate; R: (C, 6, 6) measurement covariance. Returns (T (C, 4, 4), P (C, 6, 6), the
    applied correction dx (C, 6)).
    """
    S = P_pred + R
    K = np.swapaxes(np.linalg.solve(np.swapaxes(S, -1, -2), np.swapaxes(P_pred, -1, -2)), -1, -2)
    dx = (K @ nu[..., None])[..., 0]
    P_new = (np.eye(6) - K) @ P_pred
    return T_pred @ se3_exp(dx), 0.5 * (P_new + np.swapaxes(P_new, -1, -2)), dx


def kalman_update(
    T_est: NDArray[np.float64], P_est: NDArray[np.float64],
    T_meas: NDArray[np.float64], R_meas: NDArray[np.float64], Q: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Predict (P + Q) and update with a pose measurement T_meas (C, 4, 4) of covariance R_meas."""
    nu = se3_log(np.linalg.inv(T_est) @ T_meas)
    return kalman_correct(T_est, P_est + Q, nu, R_meas)


def information_update(
    T_pred: NDArray[np.float64], P_pred: NDArray[np.float64], nu_posterior: NDArray[np.float64],
    cov_posterior: NDArray[np.float64], floor: float = 1e-12,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Kalman update (information form) of C camera filters with one optimisation cycle.

    The cycle's graph was given the prediction (T_pred (C, 4, 4), P_pred (C, 6, 6)) as its prior, so
    its solution (nu_posterior (C, 6) = solution ⊖ T_pred) and GTSAM marginal cov_posterior
    (C, 6, 6) already contain that prior. The measurement is what the cycle's data add:
    Λ_data = Λ_post − Λ_pred (eigenvalues clamped at `floor`, so a camera the cycle did not see gets
    no update) and b_data = Λ_post · nu_posterior. Fusing the graph's result with the prior again, as
    an independent measurement, would count the prior twice: every step shrunk twice, and the
    covariance shrinking every cycle however little was seen.
    Returns (T (C, 4, 4), P (C, 6, 6), the applied correction dx (C, 6)).
    """
    lam_post = np.linalg.inv(cov_posterior)
    lam_pred = np.linalg.inv(P_pred)
    lam = lam_post - lam_pred
    w, U = np.linalg.eigh(0.5 * (lam + np.swapaxes(lam, -1, -2)))
    lam_data = (U * np.maximum(w, floor)[..., None, :]) @ np.swapaxes(U, -1, -2)
    b_data = (lam_post @ nu_posterior[..., None])[..., 0]
    P_new = np.linalg.inv(lam_pred + lam_data)
    dx = (P_new @ b_data[..., None])[..., 0]
    return T_pred @ se3_exp(dx), 0.5 * (P_new + np.swapaxes(P_new, -1, -2)), dx


def consistency_inflation(
    P_pred: NDArray[np.float64], nu_posterior: NDArray[np.float64], cov_posterior: NDArray[np.float64],
    max_factor: float, rel_eps: float = 1e-6,
) -> NDArray[np.float64]:
    """Factor (C,) ≥ 1 by which each camera's covariance understates its error (covariance matching).

    If the prediction (P_pred (C, 6, 6)) were right, the cycle's posterior offset nu_posterior (C, 6)
    would be distributed N(0, P_pred − cov_posterior): the part of the prior the data replaced.
    Its normalised square d² over the directions the data informed (dof of them) is then ≈ dof; a
    camera whose d² exceeds CHI2_99 of its dof was overconfident by ≈ d² / dof (capped at max_factor
    per cycle). This is what lets a 0.50 m / 20° guess converge from the reference initial σ
    (0.025 m / 1°): every cycle that reuses queued hypotheses shrinks P as if their information
    were new, and a collapsed P pins the graph's prior where the estimate is.
    """
    D = P_pred - cov_posterior
    w, U = np.linalg.eigh(0.5 * (D + np.swapaxes(D, -1, -2)))
    keep = w > rel_eps * np.maximum(np.max(w, axis=-1, keepdims=True), 1e-300)
    proj = np.einsum("cij,ci->cj", U, nu_posterior)
    d2 = np.sum(np.where(keep, proj**2 / np.where(keep, w, 1.0), 0.0), axis=-1)
    dof = keep.sum(axis=-1)
    chi2 = CHI2_99[dof]
    return np.where((dof > 0) & (d2 > chi2), np.clip(d2 / np.maximum(dof, 1), 1.0, max_factor), 1.0)


def ceiling_factor(P: NDArray[np.float64], ceiling_m: float, ceiling_deg: float) -> NDArray[np.float64]:
    """Largest factor (C,) P (C, 6, 6) may be scaled by before a position or rotation σ (largest
    axis) exceeds the ceiling (m, degrees); ≥ 1 only where P is under it."""
    ev_rot = np.linalg.eigvalsh(P[:, :3, :3])[:, -1]
    ev_pos = np.linalg.eigvalsh(P[:, 3:, 3:])[:, -1]
    return np.minimum(np.radians(ceiling_deg) ** 2 / np.maximum(ev_rot, 1e-300),
                      ceiling_m**2 / np.maximum(ev_pos, 1e-300))


def umeyama(
    src: NDArray[np.float64], dst: NDArray[np.float64], with_scale: bool = True
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Similarity (s, R, t) minimising Σ‖dst − (s R src + t)‖² for points (N, 3) (Umeyama 1991)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float((xs**2).sum() / len(src))
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def match_initial_scale(
    T_world_camera: NDArray[np.float64], T_initial: NDArray[np.float64], ref_index: int
) -> tuple[NDArray[np.float64], float]:
    """Rescale the camera centres about the reference camera's by the Umeyama scale that maps the
    current centres onto the initial guess's: projections cannot observe scale, the guess can.

    T_world_camera, T_initial: (C, 4, 4). Returns the rescaled poses and the scale applied.
    """
    c_now, c_init = T_world_camera[:, :3, 3], T_initial[:, :3, 3]
    s, _, _ = umeyama(c_now, c_init, with_scale=True)
    out = T_world_camera.copy()
    c_ref = c_now[ref_index]
    out[:, :3, 3] = c_ref + s * (c_now - c_ref)
    return out, s


def rigid_alignment_errors(
    T_est: NDArray[np.float64], T_true: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-camera position error (m) and orientation error (deg) after the rigid (no scale) alignment
    of the estimated centres onto the true ones. T_est, T_true: (C, 4, 4) T_world_camera."""
    _, R, t = umeyama(T_est[:, :3, 3], T_true[:, :3, 3], with_scale=False)
    c = T_est[:, :3, 3] @ R.T + t
    pos = np.linalg.norm(c - T_true[:, :3, 3], axis=-1)
    R_aligned = R @ T_est[:, :3, :3]
    dR = np.swapaxes(T_true[:, :3, :3], -1, -2) @ R_aligned
    cos = np.clip((np.trace(dR, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return pos, np.degrees(np.arccos(cos))

