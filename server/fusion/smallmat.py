"""Compiled helpers for single 3×3 systems inside numba kernels (no LAPACK call, no allocation
beyond two small copies): LU with partial pivoting, the algorithm of LAPACK's gesv, so results
match numpy's solve/inv to rounding."""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray


@numba.njit(cache=True, inline="always")
def lu_solve3(M: NDArray[np.float64], r: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """out = M⁻¹ r for one 3×3 system, LU with partial pivoting (as LAPACK's gesv)."""
    A = M.copy()
    b = r.copy()
    for col in range(3):
        piv = col
        for i in range(col + 1, 3):
            if abs(A[i, col]) > abs(A[piv, col]):
                piv = i
        if piv != col:
            for k in range(3):
                A[col, k], A[piv, k] = A[piv, k], A[col, k]
            b[col], b[piv] = b[piv], b[col]
        for i in range(col + 1, 3):
            f = A[i, col] / A[col, col]
            for k in range(col, 3):
                A[i, k] -= f * A[col, k]
            b[i] -= f * b[col]
    for i in range(2, -1, -1):
        acc = b[i]
        for k in range(i + 1, 3):
            acc -= A[i, k] * out[k]
        out[i] = acc / A[i, i]


@numba.njit(cache=True, inline="always")
def lu_inv3(M: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """out = M⁻¹ (3×3), column by column through `lu_solve3`."""
    e = np.zeros(3)
    col = np.zeros(3)
    for b in range(3):
        e[:] = 0.0
        e[b] = 1.0
        lu_solve3(M, e, col)
        for i in range(3):
            out[i, b] = col[i]
