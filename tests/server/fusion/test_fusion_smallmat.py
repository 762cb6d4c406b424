"""3×3 LU helpers of the compiled kernels equal numpy's solve and inverse, pivoting included."""

from __future__ import annotations

import numpy as np

from server.fusion.smallmat import lu_inv3, lu_solve3


def test_lu_solve_and_inverse_equal_numpy() -> None:
    rng = np.random.default_rng(0)
    mats = [rng.normal(size=(3, 3)) for _ in range(20)]
    mats.append(np.array([[0.0, 2.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 3.0]]))  # zero first pivot
    mats.append(np.diag([1e-8, 1.0, 1e8]))  # badly scaled, as DLT normal equations are
    for M in mats:
        r = rng.normal(size=3)
        x, inv = np.zeros(3), np.zeros((3, 3))
        lu_solve3(M, r, x)
        lu_inv3(M, inv)
        np.testing.assert_allclose(x, np.linalg.solve(M, r), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(inv, np.linalg.inv(M), rtol=1e-10, atol=1e-12)
