"""Feedback projection: mean equals CameraModel.project, covariance matches Monte Carlo."""

from __future__ import annotations

import numpy as np
from fusion_synth import ring_cameras, scene_bodies, walkers

from api.messages import Feedback
from server.fusion.feedback import build_feedback, project_unscented


def test_projection_mean_matches_camera_model_for_tiny_covariance() -> None:
    cam = ring_cameras(3, distortion=True)["cam01"]
    X = scene_bodies(walkers(3), 0.4)[:, :17]
    cov = np.tile(np.eye(3) * 1e-12, (*X.shape[:2], 1, 1))
    proj = project_unscented(cam, X, cov)
    np.testing.assert_allclose(proj.uv_px, cam.project(X), atol=1e-6)
    assert proj.visible.all()


def test_projection_covariance_matches_monte_carlo_with_distortion() -> None:
    cam = ring_cameras(3, distortion=True)["cam00"]
    X = scene_bodies(walkers(1), 0.0)[:, :17]
    A = np.array([[0.03, 0.01, 0.0], [0.0, 0.02, 0.005], [0.0, 0.0, 0.04]])
    cov = np.tile(A @ A.T, (1, 17, 1, 1))
    proj = project_unscented(cam, X, cov)
    rng = np.random.default_rng(0)
    S = X[0][None] + rng.standard_normal((20000, 17, 3)) @ A.T
    uv = cam.project(S)
    mc_mean = uv.mean(0)
    mc_cov = np.einsum("mja,mjb->jab", uv - mc_mean, uv - mc_mean) / (len(uv) - 1)
    np.testing.assert_allclose(proj.uv_px[0], mc_mean, atol=0.3)
    for j in range(17):
        np.testing.assert_allclose(np.sqrt(np.linalg.eigvalsh(proj.cov_px2[0, j])),
                                   np.sqrt(np.linalg.eigvalsh(mc_cov[j])), rtol=0.05)


def test_joints_behind_camera_are_skipped_and_message_is_valid() -> None:
    cam = ring_cameras(3, distortion=True)["cam00"]
    X = scene_bodies(walkers(2), 0.0)[:, :17].copy()
    X[1] = cam.center_world_m - 1.0 * cam.T_world_camera[:3, 2]  # person 1 entirely behind the camera
    X[0, 3] = cam.center_world_m - 0.5 * cam.T_world_camera[:3, 2]  # one joint of person 0 behind
    cov = np.tile(np.eye(3) * 1e-4, (2, 17, 1, 1))
    conf = np.full((2, 17), 0.8)
    fb = build_feedback("cam00", cam, [7, 8], X, cov, conf, frameset_id=3, capture_time_s=1.1,
                        source_capture_time_s=1.0, now_s=1.05)
    again = Feedback.model_validate(fb.model_dump())  # what model_construct built is valid
    assert [p.track_id for p in again.persons] == [7]
    p = again.persons[0]
    assert p.confidence[3] == 0.0 and p.confidence[0] == 0.8
    assert again.capture_time_s == 1.1 and again.source_capture_time_s == 1.0 and again.server_time_s == 1.05
    assert p.box_px[0] == min(uv[0] for uv, c in zip(p.uv_px, p.confidence, strict=True) if c > 0)


def test_slightly_indefinite_covariance_still_projects() -> None:
    # round-off in a filter can leave a covariance a hair indefinite; the UT must not fail on it
    cam = ring_cameras(3)["cam00"]
    X = scene_bodies(walkers(1), 0.0)[:, :17]
    cov = np.tile(np.diag([1e-4, 1e-4, -1e-12]), (1, 17, 1, 1))
    proj = project_unscented(cam, X, cov)
    assert np.isfinite(proj.cov_px2).all() and proj.visible.all()


def test_multi_camera_projection_equals_per_camera() -> None:
    from server.fusion.feedback import project_unscented_multi

    cams = list(ring_cameras(4).values())
    X = scene_bodies(walkers(2), 0.2)[:, :17]
    cov = np.tile(np.eye(3) * 4e-4, (*X.shape[:2], 1, 1))
    multi = project_unscented_multi(cams, np.broadcast_to(X, (4, *X.shape)),
                                    np.broadcast_to(cov, (4, *cov.shape)))
    for s, cam in enumerate(cams):
        one = project_unscented(cam, X, cov)
        np.testing.assert_allclose(multi.uv_px[s], one.uv_px)
        np.testing.assert_allclose(multi.cov_px2[s], one.cov_px2)
        np.testing.assert_allclose(multi.uv_px[s], cam.project(X), atol=0.5)


def test_huge_covariances_are_scaled_down_and_stay_positive_definite() -> None:
    from server.fusion.feedback import MAX_COV_PX2

    cam = ring_cameras(3)["cam00"]
    X = scene_bodies(walkers(1), 0.0)[:, :17]
    A = np.array([[1.3, 0.9, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 0.3]])  # metres: a long-lost track
    cov = np.tile(A @ A.T, (1, 17, 1, 1))
    fb = build_feedback("cam00", cam, [1], X, cov, np.full((1, 17), 0.5), frameset_id=0, capture_time_s=0.0,
                        source_capture_time_s=0.0, now_s=0.0)
    c = np.array(Feedback.model_validate(fb.model_dump()).persons[0].cov_px2)
    vis = np.array(fb.persons[0].confidence) > 0
    assert vis.any() and np.max(np.array(fb.persons[0].cov_px2)[vis][:, [0, 2]]) > 0.99 * MAX_COV_PX2
    xx, xy, yy = c[vis].T
    assert np.all(np.maximum(xx, yy) <= MAX_COV_PX2 * (1 + 1e-9))
    assert np.all(xx * yy - xy * xy > 0)


def test_compiled_projection_equals_numpy_sigma_points() -> None:
    from server.fusion.feedback import project_unscented_multi, project_unscented_numpy

    cams = list(ring_cameras(4, distortion=True).values())
    rng = np.random.default_rng(3)
    X = np.stack([scene_bodies(walkers(3), 0.1 * s)[:, :17] for s in range(4)])  # (4, 3, 17, 3)
    A = rng.normal(0.0, 0.05, (*X.shape, 3))
    cov = A @ np.swapaxes(A, -1, -2)
    X[0, 0, 3] = np.nan  # a joint the track lacks
    cov[1, 1, 4] = np.nan
    X[2, 2, :5] = cams[2].center_world_m + np.array([0.0, 0.0, 0.05])  # at the camera: sigma points behind it
    X[3, 0, 0] += 40.0  # far outside the image
    fast, ref = project_unscented_multi(cams, X, cov), project_unscented_numpy(cams, X, cov)
    np.testing.assert_array_equal(fast.visible, ref.visible)
    assert not fast.visible.all() and fast.visible.any()
    np.testing.assert_allclose(fast.uv_px, ref.uv_px, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(fast.cov_px2, ref.cov_px2, rtol=1e-9, atol=1e-9)


def test_indefinite_covariance_takes_the_numpy_square_root() -> None:
    from server.fusion.feedback import project_unscented_multi, project_unscented_numpy

    cams = list(ring_cameras(2).values())
    X = np.stack([scene_bodies(walkers(1), 0.0)[:, :17]] * 2)
    cov = np.tile(np.diag([4e-4, 4e-4, -1e-6]), (*X.shape[:-1], 1, 1))  # round-off made it indefinite
    fast, ref = project_unscented_multi(cams, X, cov), project_unscented_numpy(cams, X, cov)
    np.testing.assert_array_equal(fast.uv_px, ref.uv_px)
    np.testing.assert_array_equal(fast.cov_px2, ref.cov_px2)
    assert np.isfinite(fast.cov_px2).all()


def test_projection_of_no_tracks_is_empty() -> None:
    from server.fusion.feedback import project_unscented_multi

    cams = list(ring_cameras(2).values())
    p = project_unscented_multi(cams, np.zeros((2, 0, 17, 3)), np.zeros((2, 0, 17, 3, 3)))
    assert p.uv_px.shape == (2, 0, 17, 2) and p.cov_px2.shape == (2, 0, 17, 2, 2) and p.visible.shape == (2, 0, 17)
