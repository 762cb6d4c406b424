"""The wire form of a 2×2 covariance: its three unique entries (xx, xy, yy), px² (api/messages.py)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def to_wire(cov: ArrayLike) -> NDArray[np.float64]:
    """2×2 covariances (..., 2, 2) → (xx, xy, yy) (..., 3); the off-diagonal is symmetrised."""
    c = np.asarray(cov, dtype=np.float64)
    return np.stack([c[..., 0, 0], 0.5 * (c[..., 0, 1] + c[..., 1, 0]), c[..., 1, 1]], axis=-1)


def from_wire(cov3: ArrayLike, diagonal_floor: float = 0.0) -> NDArray[np.float64]:
    """(xx, xy, yy) (..., 3) → 2×2 covariances (..., 2, 2), with `diagonal_floor` added to xx and yy."""
    c = np.asarray(cov3, dtype=np.float64)
    S = np.empty((*c.shape[:-1], 2, 2))
    S[..., 0, 0] = c[..., 0] + diagonal_floor
    S[..., 0, 1] = S[..., 1, 0] = c[..., 1]
    S[..., 1, 1] = c[..., 2] + diagonal_floor
    return S
