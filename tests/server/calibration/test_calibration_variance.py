from __future__ import annotations

import numpy as np

from server.calibration.optimise import variance_factor


def test_variance_factor_is_the_ratio_of_actual_to_claimed_keypoint_variance() -> None:
    rng = np.random.default_rng(0)
    claimed = np.array([[4.0, 1.0], [1.0, 2.0]]) * 1e-6
    r = rng.multivariate_normal(np.zeros(2), 0.16 * claimed, size=20000)  # actual σ = 0.4 × claimed
    d2 = np.einsum("ni,ni->n", r, np.linalg.solve(claimed, r.T).T)
    assert abs(variance_factor(d2, 0, 0) - 0.16) < 0.01
    # Residuals of a solve are smaller than the noise by the dof it absorbed: the factor corrects for it.
    assert variance_factor(d2, 2000, 10) > variance_factor(d2, 0, 0) * 1.1
    # A tail of mixed views (50× the variance) barely moves the median-based estimate.
    d2[:1000] *= 50.0
    assert abs(variance_factor(d2, 0, 0) - 0.16) < 0.02
    assert np.isnan(variance_factor(np.zeros(0), 0, 0))
