"""SO(3)/SE(3) exponential and logarithm, vectorised over leading axes.

Tangent vectors are xi = [ω (3, rad), v (3, m)], GTSAM's Pose3 order, with right perturbation
T = T̂ · Exp(xi): the same chart the GTSAM marginal covariances are expressed in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

_SMALL = 1e-8


def hat(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 3) -> skew matrices (..., 3, 3)."""
    S = np.zeros((*w.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def _coeffs(theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """a = sinθ/θ, b = (1-cosθ)/θ², c = (θ - sinθ)/θ³ with Taylor series near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1 - t2 / 6, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24, (1 - np.cos(ts)) / (ts * ts))
    c = np.where(small, 1 / 6 - t2 / 120, (ts - np.sin(ts)) / (ts**3))
    return a, b, c


def so3_exp(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vectors (..., 3) rad -> rotation matrices (..., 3, 3)."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    a, b, _ = _coeffs(theta)
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) rad (angles < π)."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
                 axis=-1)
    s = np.sin(theta)
    scale = np.where(theta < 1e-4, 0.5 + theta**2 / 12, theta / (2 * np.where(s < _SMALL, 1.0, s)))
    return v * scale[..., None]


def angle_deg(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation angle of matrices (..., 3, 3) in degrees."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def se3_exp(xi: NDArray[np.float64]) -> NDArray[np.float64]:
    """Tangent vectors (..., 6) [ω, v] -> rigid transforms (..., 4, 4)."""
    w, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    a, b, c = _coeffs(theta)
    W = hat(w)
    W2 = W @ W
    V = np.eye(3) + b * W + c * W2
    T = np.zeros((*xi.shape[:-1], 4, 4))
    T[..., :3, :3] = np.eye(3) + a * W + b * W2
    T[..., :3, 3] = (V @ v[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rigid transforms (..., 4, 4) -> tangent vectors (..., 6) [ω, v]."""
    w = so3_log(T[..., :3, :3])
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    a, b, _ = _coeffs(theta)
    W = hat(w)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    # V⁻¹ = I - W/2 + (1/θ²)(1 - a/(2b)) W²
    k = np.where(small, 1 / 12 + theta**2 / 720, (1 - a / (2 * b)) / (ts * ts))
    V_inv = np.eye(3) - 0.5 * W + k * (W @ W)
    v = (V_inv @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([w, v], axis=-1)


def invert(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of rigid transforms (..., 4, 4)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out
