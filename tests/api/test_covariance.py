"""The wire form (xx, xy, yy) of 2×2 covariances converts both ways."""

from __future__ import annotations

import numpy as np

from api.covariance import from_wire, to_wire


def test_round_trip_and_floor() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 17, 2, 2))
    S = A @ np.swapaxes(A, -1, -2)  # symmetric positive semi-definite
    wire = to_wire(S)
    assert wire.shape == (5, 17, 3)
    np.testing.assert_allclose(from_wire(wire), S)
    floored = from_wire(wire, diagonal_floor=2.0)
    np.testing.assert_allclose(floored - S, np.broadcast_to(2.0 * np.eye(2), S.shape))


def test_asymmetric_input_is_symmetrised() -> None:
    np.testing.assert_allclose(to_wire(np.array([[4.0, 1.0], [3.0, 9.0]])), [4.0, 2.0, 9.0])
