"""Skeleton graph: bones pull a stretched limb back; marginals equal GTSAM's; unmeasured joints."""

from __future__ import annotations

import gtsam
import numpy as np
from fusion_synth import standing_body

from api.joints import BONE_PAIRS, N_BODY, B
from server.fusion.skeleton import SkeletonInput, default_bones, marginal_covariances, refine


def _input(xyz: np.ndarray, sigma_m: float, pred: np.ndarray | None = None) -> SkeletonInput:
    K = xyz.shape[0]
    cov = np.tile(np.eye(3) * sigma_m**2, (K, N_BODY, 1, 1))
    nan = np.full_like(xyz, np.nan)
    bm, bs = default_bones(K)
    return SkeletonInput(xyz, cov, nan if pred is None else pred,
                         np.full_like(cov, np.nan) if pred is None else cov.copy(), bm, bs)


def test_bone_factor_pulls_stretched_forearm_back() -> None:
    body = standing_body()[None]
    stretched = body.copy()
    e, w = B["l_elbow"], B["l_wrist"]
    d = body[0, w] - body[0, e]
    stretched[0, w] = body[0, e] + d / np.linalg.norm(d) * 0.40  # forearm 0.40 m instead of ~0.25
    est = refine(_input(stretched, 0.05))
    before = 0.40
    after = np.linalg.norm(est.xyz_m[0, w] - est.xyz_m[0, e])
    assert after < before - 0.05  # pulled substantially toward the 0.25 m mean
    # a tightly measured limb moves much less: the factor trades off against the priors
    # (σ_prior = 1.5 cm floor vs σ_bone = 6.3 cm: closed form ≈ 0.15 m · 2σp²/(σb² + 2σp²) ≈ 1.5 cm)
    tight = refine(_input(stretched, 0.002))
    np.testing.assert_allclose(np.linalg.norm(tight.xyz_m[0, w] - tight.xyz_m[0, e]), 0.385, atol=0.005)


def test_marginals_match_gtsam() -> None:
    rng = np.random.default_rng(0)
    xyz = standing_body()[None] + rng.normal(0, 0.01, (1, N_BODY, 3))
    inp = _input(xyz, 0.02)
    est = refine(inp)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    cov_floor = inp.cov_m2[0] + 0.015**2 * np.eye(3)
    for j in range(N_BODY):
        graph.add(gtsam.PriorFactorPoint3(j, xyz[0, j], gtsam.noiseModel.Gaussian.Covariance(cov_floor[j])))
        values.insert(j, est.xyz_m[0, j])
    for b, (a, c) in enumerate(BONE_PAIRS):
        graph.add(gtsam.RangeFactor3(int(a), int(c), float(inp.bone_mean_m[0, b]),
                                     gtsam.noiseModel.Isotropic.Sigma(1, float(inp.bone_sigma_m[0, b]))))
    marg = gtsam.Marginals(graph, values)
    for j in range(N_BODY):
        np.testing.assert_allclose(est.cov_m2[0, j], marg.marginalCovariance(j), rtol=1e-6, atol=1e-12)


def test_unmeasured_joint_estimated_from_prediction_and_flagged() -> None:
    body = standing_body()[None]
    meas = body.copy()
    meas[0, B["r_wrist"]] = np.nan
    pred = body + np.array([0.02, 0.0, 0.0])
    est = refine(_input(meas, 0.01, pred=pred))
    assert not est.measured[0, B["r_wrist"]]
    assert est.measured[0, B["r_elbow"]]
    assert np.linalg.norm(est.xyz_m[0, B["r_wrist"]] - body[0, B["r_wrist"]]) < 0.05
    # a joint with neither measurement nor prediction stays unknown
    est2 = refine(_input(meas, 0.01))
    assert np.isnan(est2.xyz_m[0, B["r_wrist"]]).all()


def test_marginal_covariances_shrink_with_bones() -> None:
    xyz = standing_body()[None]
    prior = np.tile(np.eye(3) * 0.05**2, (1, N_BODY, 1, 1))
    ok = np.ones((1, N_BODY), bool)
    _, bs = default_bones(1)
    with_bones = marginal_covariances(xyz, prior, ok, bs, np.ones((1, len(BONE_PAIRS)), bool))
    without = marginal_covariances(xyz, prior, ok, bs, np.zeros((1, len(BONE_PAIRS)), bool))
    np.testing.assert_allclose(without[0], prior[0])
    assert np.all(np.trace(with_bones[0], axis1=1, axis2=2) < np.trace(prior[0], axis1=1, axis2=2))


def test_numpy_solver_equals_gtsam() -> None:
    rng = np.random.default_rng(4)
    body = np.stack([standing_body(s) for s in (0.9, 1.0, 1.1)])
    xyz = body + rng.normal(0, 0.03, body.shape)
    xyz[0, B["l_wrist"]] = np.nan
    xyz[1, [B["nose"], B["l_eye"], B["r_eye"]]] = np.nan
    pred = body + rng.normal(0, 0.02, body.shape)
    pred[2] = np.nan  # person 2 has no track
    inp = _input(xyz, 0.03, pred=pred)
    # run both to convergence: they find the same optimum and the same marginals
    a = refine(inp, solver="numpy", relative_tol=1e-12, absolute_tol=0.0)
    b = refine(inp, solver="gtsam", relative_tol=1e-12, absolute_tol=0.0)
    np.testing.assert_allclose(a.xyz_m, b.xyz_m, atol=1e-5, equal_nan=True)  # 10 µm (10-iteration cap)
    np.testing.assert_allclose(a.cov_m2, b.cov_m2, rtol=2e-3, atol=1e-7, equal_nan=True)  # variances ~1e-3 m²
    # with the production tolerance they agree to well below a millimetre
    c = refine(inp, solver="numpy")
    d = refine(inp, solver="gtsam")
    np.testing.assert_allclose(c.xyz_m, d.xyz_m, atol=1e-3, equal_nan=True)


def test_graph_priors_floor_measurements_and_predictions_and_start_away_from_far_predictions() -> None:
    from server.fusion.skeleton import (
        FAR_PREDICTION_M,
        MEASUREMENT_COV_FLOOR_M2,
        PREDICTION_COV_FLOOR_M2,
        _graph_priors,
    )

    body = standing_body()[None]
    meas = body.copy()
    meas[0, B["r_wrist"]] = np.nan  # predicted only
    meas[0, B["l_ear"]] = np.nan  # in no way known
    pred = body + 0.02
    pred[0, B["l_ear"]] = np.nan
    pred[0, B["nose"]] = body[0, B["nose"]] + [FAR_PREDICTION_M + 0.1, 0.0, 0.0]  # a stale track's nose
    inp = _input(meas, 0.01, pred=pred)
    prior, prior_cov, init, info, bone_ok = _graph_priors(
        inp.xyz_m, inp.cov_m2, inp.pred_xyz_m, inp.pred_cov_m2, BONE_PAIRS, MEASUREMENT_COV_FLOOR_M2,
        PREDICTION_COV_FLOOR_M2, FAR_PREDICTION_M)
    w, ear, nose, elbow = B["r_wrist"], B["l_ear"], B["nose"], B["r_elbow"]
    np.testing.assert_array_equal(prior[0, w], pred[0, w])
    np.testing.assert_allclose(prior_cov[0, w], inp.pred_cov_m2[0, w] + PREDICTION_COV_FLOOR_M2 * np.eye(3))
    np.testing.assert_allclose(prior_cov[0, elbow], inp.cov_m2[0, elbow] + MEASUREMENT_COV_FLOOR_M2 * np.eye(3))
    np.testing.assert_array_equal(prior[0, elbow], meas[0, elbow])
    np.testing.assert_allclose(info[0, elbow], np.linalg.inv(prior_cov[0, elbow]), rtol=1e-12)
    np.testing.assert_array_equal(init[0, elbow], pred[0, elbow])  # the track's prediction starts LM
    np.testing.assert_array_equal(init[0, nose], meas[0, nose])  # … unless it is far from the measurement
    np.testing.assert_array_equal(prior[0, ear], 0.0)
    np.testing.assert_array_equal(prior_cov[0, ear], np.eye(3))
    np.testing.assert_array_equal(info[0, ear], np.eye(3))
    ear_bones = (BONE_PAIRS == ear).any(axis=1)
    assert not bone_ok[0, ear_bones].any() and bone_ok[0, ~ear_bones].all()
