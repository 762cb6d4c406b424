"""Unscented transform helpers (sigma points and weighted moments), batched over leading axes."""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

# Reference parameters, "Backend: human pose": unscented transform κ = 0.5.
UT_KAPPA: Final = 0.5

# Added to a covariance before its Cholesky factor so that singular (e.g. rank-deficient) inputs
# still give sigma points; far below any physical variance we handle (m², normalised², px²).
CHOL_JITTER: Final = 1e-12


def psd_sqrt(cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """A square root L (L Lᵀ = cov) of symmetric PSD matrices (..., n, n).

    Cholesky when every matrix is positive definite; otherwise (round-off made one slightly
    indefinite) the symmetric eigen-square-root with negative eigenvalues clipped to zero.
    """
    n = cov.shape[-1]
    sym = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    try:
        return np.linalg.cholesky(sym + CHOL_JITTER * np.eye(n))
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(sym)
        return V * np.sqrt(np.maximum(w, 0.0))[..., None, :]


def sigma_points(
    mean: NDArray[np.float64], cov: NDArray[np.float64], kappa: float = UT_KAPPA
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Julier sigma points.

    mean: (..., n); cov: (..., n, n). Returns points (..., 2n+1, n) — the mean first, then
    mean ± columns of sqrt((n+κ)·cov) — and weights (2n+1,) summing to one.
    """
    n = mean.shape[-1]
    L = psd_sqrt((n + kappa) * cov)
    cols = np.swapaxes(L, -1, -2)  # (..., n, n): row i = column i of L
    m = mean[..., None, :]
    points = np.concatenate([m, m + cols, m - cols], axis=-2)
    weights = np.full(2 * n + 1, 0.5 / (n + kappa))
    weights[0] = kappa / (n + kappa)
    return points, weights


def weighted_moments(
    points: NDArray[np.float64], weights: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean (..., m) and covariance (..., m, m) of transformed sigma points (..., S, m).

    weights: (S,) or broadcastable to (..., S).
    """
    w = np.broadcast_to(weights, points.shape[:-1])
    mean = np.matmul(w[..., None, :], points)[..., 0, :]
    d = points - mean[..., None, :]
    cov = np.matmul(np.swapaxes(d * w[..., None], -1, -2), d)
    return mean, cov
