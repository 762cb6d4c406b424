from __future__ import annotations

import gtsam
import numpy as np
import pytest

from server.calibration.associate import depth_interval, segment_distance
from server.calibration.checks import SolveSupport, components, unconstrained_cameras
from server.calibration.lie import se3_exp, se3_log, so3_exp
from server.calibration.refine import (
    ceiling_factor,
    consistency_inflation,
    information_update,
    kalman_update,
    match_initial_scale,
    pose_covariance,
    rigid_alignment_errors,
    umeyama,
)

RNG = np.random.default_rng(7)


def test_se3_exp_log_match_gtsam_and_round_trip() -> None:
    xi = RNG.normal(scale=0.5, size=(20, 6))
    T = se3_exp(xi)
    for k in range(20):
        np.testing.assert_allclose(T[k], gtsam.Pose3.Expmap(xi[k]).matrix(), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)
    np.testing.assert_allclose(se3_log(se3_exp(np.zeros((1, 6)))), 0.0, atol=1e-15)


def test_kalman_update_moves_by_the_gain_in_the_tangent_space() -> None:
    T0 = se3_exp(RNG.normal(size=(3, 6)))
    dx = np.array([[0.01, 0, 0, 0.1, 0, 0]] * 3)
    T_meas = T0 @ se3_exp(dx)
    P = np.broadcast_to(np.eye(6), (3, 6, 6)).copy()
    R = np.broadcast_to(3 * np.eye(6), (3, 6, 6)).copy()
    T1, P1, applied = kalman_update(T0, P, T_meas, R, np.zeros((6, 6)))
    np.testing.assert_allclose(applied, 0.25 * dx, atol=1e-9)  # K = 1 / (1 + 3)
    np.testing.assert_allclose(P1, 0.75 * P, atol=1e-12)
    np.testing.assert_allclose(T1, T0 @ se3_exp(0.25 * dx), atol=1e-12)


def test_information_update_takes_the_graph_posterior_once() -> None:
    T = se3_exp(RNG.normal(size=(2, 6)))
    prior = np.broadcast_to(pose_covariance(0.025, 1.0), (2, 6, 6)).copy()
    data = pose_covariance(0.01, 0.3)
    posterior = np.linalg.inv(np.linalg.inv(prior) + np.linalg.inv(data))
    nu = np.array([[0.01, 0.0, -0.005, 0.02, 0.01, 0.0], [0.0] * 6])
    posterior[1] = prior[1]  # the second camera saw nothing this cycle
    T1, P1, dx = information_update(T, prior, nu, posterior)
    np.testing.assert_allclose(dx, nu, atol=1e-12)  # the posterior itself, not shrunk again
    np.testing.assert_allclose(P1[0], posterior[0], rtol=1e-9)
    np.testing.assert_allclose(P1[1], prior[1], rtol=1e-6)  # no information: covariance unchanged
    np.testing.assert_allclose(T1[1], T[1], atol=1e-12)


def test_umeyama_recovers_a_similarity_and_scale_matching_keeps_the_reference() -> None:
    src = RNG.normal(size=(10, 3))
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    dst = 1.7 * src @ R.T + [1.0, 2.0, 3.0]
    s, R_est, t = umeyama(src, dst)
    assert s == pytest.approx(1.7)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    T = np.broadcast_to(np.eye(4), (10, 4, 4)).copy()
    T[:, :3, 3] = src
    T_big = T.copy()
    T_big[:, :3, 3] = src[3] + 1.2 * (src - src[3])
    T_fixed, scale = match_initial_scale(T_big, T, ref_index=3)
    assert scale == pytest.approx(1 / 1.2)
    np.testing.assert_allclose(T_fixed, T, atol=1e-12)


def test_rigid_alignment_errors_ignore_a_global_motion() -> None:
    T = se3_exp(RNG.normal(size=(6, 6)))
    G = se3_exp(np.array([[0.2, 0.1, -0.3, 1.0, 2.0, 3.0]]))[0]
    pos, rot = rigid_alignment_errors(G @ T, T)
    assert pos.max() < 1e-9 and rot.max() < 1e-5


def test_segment_distance_closed_form_cases() -> None:
    p0, p1 = np.array([0.0, 0, 0]), np.array([1.0, 0, 0])
    assert segment_distance(p0, p1, np.array([0.5, 1.0, -1]), np.array([0.5, 1.0, 1])) == pytest.approx(1.0)
    assert segment_distance(p0, p1, np.array([2.0, 0, 0]), np.array([3.0, 0, 0])) == pytest.approx(1.0)
    assert segment_distance(p0, p1, np.array([0.5, 0.0, 0]), np.array([0.5, 0.0, 0])) == pytest.approx(0.0)
    assert segment_distance(p0, p1, np.array([-1.0, 2, 0]), np.array([-1.0, 3, 0])) == pytest.approx(np.sqrt(5))


def test_depth_interval_brackets_an_upright_person() -> None:
    xn = np.zeros((1, 17, 2))
    h_m, z_m = 1.8, 5.0  # a 1.80 m person at 5 m, seen front-on
    xn[0, 5], xn[0, 6] = [0.1753 * h_m / 2 / z_m, 0], [-0.1753 * h_m / 2 / z_m, 0]
    xn[0, 11], xn[0, 12] = [0.1526 * h_m / 2 / z_m, 0.2924 * h_m / z_m], [-0.1526 * h_m / 2 / z_m, 0.2924 * h_m / z_m]
    near, far = depth_interval(xn, 1.70, 2.00)[0]
    assert near < z_m < far
    assert far - near < 0.5 * z_m


def test_disconnected_camera_graph_names_the_cameras_and_why() -> None:
    ids = ("a", "b", "c", "d", "e")
    co = np.zeros((5, 5), dtype=bool)
    co[0, 1] = co[1, 0] = True  # a–b overlap, c–d overlap, e sees nobody
    co[2, 3] = co[3, 2] = True
    assert components(co | np.eye(5, dtype=bool)).tolist() == [0, 0, 2, 2, 4]
    bad = unconstrained_cameras(ids, 0, np.array([50, 50, 50, 50, 0]), np.array([100, 100, 100, 100, 0]), co)
    assert set(bad) == {"c", "d", "e"}
    assert "disconnected" in bad["c"] and "'a'" not in bad["c"] and "reference camera a" in bad["c"]
    assert bad["e"].startswith("no person seen")


def test_consistency_inflation_leaves_a_consistent_filter_and_scales_an_overconfident_one() -> None:
    """Linear-Gaussian check: prior P, data R; the posterior offset's spread is P − P_post. Offsets
    drawn from the right prior are not inflated (≥ 99 % of the time); offsets drawn from a prior 9×
    wider (σ 3× the filter's) are, by ≈ 9 on average."""
    rng = np.random.default_rng(3)
    n = 2000
    P = np.broadcast_to(pose_covariance(0.025, 1.0), (n, 6, 6))
    R = np.broadcast_to(pose_covariance(0.01, 0.3), (n, 6, 6))
    post = np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(R))
    gain = post @ np.linalg.inv(R)  # posterior offset = gain · (data − prior mean)

    def offsets(scale: float) -> np.ndarray:
        err = rng.multivariate_normal(np.zeros(6), scale**2 * P[0], size=n)  # true − estimate
        data = err + rng.multivariate_normal(np.zeros(6), R[0], size=n)
        return np.einsum("nij,nj->ni", gain, data)

    ok = consistency_inflation(P, offsets(1.0), post, 100.0)
    assert np.mean(ok > 1.0) < 0.02 and np.all(ok >= 1.0)
    wide = consistency_inflation(P, offsets(3.0), post, 100.0)
    assert np.mean(wide > 1.0) > 0.8
    assert 5.0 < np.median(wide[wide > 1.0]) < 15.0
    assert np.max(consistency_inflation(P, 100 * offsets(3.0), post, 16.0)) == 16.0  # capped


def test_ceiling_factor_is_the_scale_that_brings_the_largest_sigma_to_the_ceiling() -> None:
    P = np.stack([pose_covariance(0.025, 1.0), pose_covariance(0.2, 1.0), pose_covariance(0.01, 8.0)])
    f = ceiling_factor(P, 0.10, 4.0)
    assert f == pytest.approx([16.0, 0.25, 0.25])
    for c in range(3):  # after scaling, the binding σ sits exactly at its ceiling
        sig_m = np.sqrt(np.max(np.linalg.eigvalsh(f[c] * P[c, 3:, 3:])))
        sig_deg = np.degrees(np.sqrt(np.max(np.linalg.eigvalsh(f[c] * P[c, :3, :3]))))
        assert max(sig_m / 0.10, sig_deg / 4.0) == pytest.approx(1.0)


def test_after_a_joint_solve_the_cameras_it_did_not_take_are_unconstrained_and_those_it_took_are_not() -> None:
    """Cycles' counts say b and c were optimised and d never overlapped; the joint solve took b and d
    (≥ 200 factors each) but gave c only 54: c is reported, d is calibrated; b, once resected after the
    solve, is reported until a solve takes it."""
    ids = ("a", "b", "c", "d")
    cycles_co = np.ones((4, 4), dtype=bool)
    cycles_co[3, :] = cycles_co[:, 3] = False
    solve_co = np.ones((4, 4), dtype=bool)
    detections = np.array([500, 400, 6, 110])
    observations = np.array([4000, 3000, 264, 0])
    before = unconstrained_cameras(ids, 0, detections, observations, cycles_co)
    assert set(before) == {"d"} and "no overlap" in before["d"]
    taken = np.array([False, True, False, True])  # the reference is never among the taken
    solve = SolveSupport(taken, np.array([6000, 4000, 54, 322]), solve_co, 200)
    after = unconstrained_cameras(ids, 0, detections, observations, cycles_co, solve=solve)
    assert set(after) == {"c"}
    assert "54 keypoint observations in the joint solve (< 200)" in after["c"] and "did not take" in after["c"]
    moved = SolveSupport(taken, solve.factors, solve_co, 200, resected_since=np.array([False, True, False, False]))
    again = unconstrained_cameras(ids, 0, detections, observations, cycles_co, solve=moved)
    assert set(again) == {"b", "c"} and again["b"].startswith("placed by resection after the latest joint solve")
    apart = solve_co.copy()
    apart[3, :3] = apart[:3, 3] = False  # d shares no landmark with the others in the solve
    assert "disconnected" in unconstrained_cameras(ids, 0, detections, observations, cycles_co,
                                                   solve=SolveSupport(taken & [True, True, True, False], solve.factors,
                                                                      apart, 200))["d"]
