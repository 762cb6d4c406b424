"""Triangulation: exactness with distortion, covariance (linearised and UT) vs Monte Carlo, leave-one-out."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_synth import frameset_for, ring_cameras, scene_bodies, standing_body, walkers

from server.fusion.detections import stack_detections
from server.fusion.triangulate import CovarianceMethod, triangulate


def _members_by_person(det, n_persons: int, order: list[list[int]]) -> np.ndarray:
    """Members matrix (C, V) when each view lists persons in the given order."""
    V = len(det.sensor_ids)
    members = np.full((n_persons, V), -1, dtype=np.int64)
    for v in range(V):
        rows = np.flatnonzero(det.view == v)
        for i, p in enumerate(order[v]):
            members[p, v] = rows[i]
    return members


def _unshuffled_frameset(cams, bodies_coco, noise_px=0.0, seed=0):
    rng = np.random.default_rng(seed)
    fs = frameset_for(cams, bodies_coco, 0.0, 0, rng, noise_px=noise_px)
    return fs


def test_point_seen_by_n_cameras_triangulates_exactly_with_distortion() -> None:
    for n in (2, 3, 6):
        cams = ring_cameras(n, distortion=True)
        body = standing_body()[None, :17]
        fs = _unshuffled_frameset(cams, body)
        det = stack_detections(fs, cams)
        members = np.arange(n, dtype=np.int64)[None, :]  # one person per view, in view order
        tri = triangulate(det, members)
        assert tri.valid.all()
        np.testing.assert_allclose(tri.xyz_m[0], body[0], atol=1e-6)


@pytest.mark.parametrize("method", ["linear", "unscented"])
def test_covariance_matches_monte_carlo(method: CovarianceMethod) -> None:
    cams = ring_cameras(3, distortion=True)
    body = standing_body()[None, :17]
    fs = _unshuffled_frameset(cams, body, noise_px=2.0)  # covariance says 2 px, plus the 1 px² floor
    det = stack_detections(fs, cams)
    members = np.arange(3, dtype=np.int64)[None, :]
    tri = triangulate(det, members, reproj_gate=np.inf, covariance=method)

    rng = np.random.default_rng(3)
    samples = []
    L = np.linalg.cholesky(det.cov_n)  # (N, J, 2, 2)
    for _ in range(3000):
        noisy = det.xn + np.einsum("njab,njb->nja", L, rng.standard_normal(det.xn.shape))
        det_s = type(det)(**{**det.__dict__, "xn": noisy})
        samples.append(triangulate(det_s, members, reproj_gate=np.inf).xyz_m[0])
    S = np.array(samples)  # (M, J, 3)
    mc_cov = np.einsum("mja,mjb->jab", S - S.mean(0), S - S.mean(0)) / (len(S) - 1)
    for j in (0, 5, 9, 15):
        # Compare the covariances through their principal standard deviations (10 % tolerance:
        # 3000 samples give ~2.6 % on a σ; both propagations are approximations of a nonlinear map).
        est = np.sqrt(np.linalg.eigvalsh(tri.cov_m2[0, j]))
        mc = np.sqrt(np.linalg.eigvalsh(mc_cov[j]))
        np.testing.assert_allclose(est, mc, rtol=0.10)


def test_leave_one_out_rejects_corrupted_view() -> None:
    cams = ring_cameras(4, distortion=False)
    body = standing_body()[None, :17]
    fs = _unshuffled_frameset(cams, body, noise_px=0.3, seed=1)
    det = stack_detections(fs, cams)
    bad_view = 2
    row = int(np.flatnonzero(det.view == bad_view)[0])
    xn = det.xn.copy()
    xn[row, 9] += [0.15, -0.1]  # left wrist wildly off in one camera
    det_bad = type(det)(**{**det.__dict__, "xn": xn})
    members = np.arange(4, dtype=np.int64)[None, :]
    tri = triangulate(det_bad, members)
    assert not tri.used[0, bad_view, 9]
    assert tri.used[0, :, 9].sum() == 3
    assert tri.used[0, bad_view, 0]  # the other joints of that view stay
    assert np.linalg.norm(tri.xyz_m[0, 9] - body[0, 9]) < 0.01
    no_loo = triangulate(det_bad, members, reproj_gate=np.inf)
    assert np.linalg.norm(no_loo.xyz_m[0, 9] - body[0, 9]) > 0.05


def test_two_persons_vectorised() -> None:
    cams = ring_cameras(4)
    bodies = scene_bodies(walkers(2), 0.5)[:, :17]
    fs = frameset_for(cams, bodies, 0.0, 0, np.random.default_rng(0), noise_px=0.0)
    det = stack_detections(fs, cams)
    # percepts shuffle persons; identify each detection by its nose pixel
    order = []
    for v, cam in enumerate(det.cameras):
        rows = np.flatnonzero(det.view == v)
        nose = np.stack([cam.project(b[0]) for b in bodies])
        order.append([int(np.argmin(np.linalg.norm(nose - det.uv_px[r, 0], axis=1))) for r in rows])
    members = _members_by_person(det, 2, order)
    tri = triangulate(det, members)
    np.testing.assert_allclose(tri.xyz_m, bodies, atol=1e-6)


def test_undistort_jacobian_matches_finite_differences() -> None:
    from server.fusion.detections import undistort_jacobian

    cam = ring_cameras(1, distortion=True)["cam00"]
    uv = np.array([[10.0, 20.0], [516.0, 388.0], [1000.0, 700.0], [300.0, 650.0]])
    h = 1e-3
    und = cam.undistort_to_normalised
    fd = np.stack([(und(uv + [h, 0]) - und(uv - [h, 0])) / (2 * h),
                   (und(uv + [0, h]) - und(uv - [0, h])) / (2 * h)], axis=-1)
    np.testing.assert_allclose(undistort_jacobian(cam, uv), fd, rtol=1e-5, atol=1e-9)


def test_compiled_linear_triangulation_equals_numpy() -> None:
    from server.fusion.triangulate import triangulate_numpy

    cams = ring_cameras(5, distortion=True)
    bodies = scene_bodies(walkers(3), 0.3)[:, :17]
    fs = frameset_for(cams, bodies, 0.0, 0, np.random.default_rng(2), noise_px=1.0)
    det = stack_detections(fs, cams)
    rng = np.random.default_rng(5)
    xn = det.xn.copy()
    xn[rng.integers(0, det.n, 12), rng.integers(0, 17, 12)] += rng.normal(0.0, 0.1, (12, 2))  # outliers: LOO
    conf = det.conf.copy()
    conf[rng.integers(0, det.n, 20), rng.integers(0, 17, 20)] = 0.1  # below min_conf: views missing
    det = type(det)(**{**det.__dict__, "xn": xn, "conf": conf})
    # any grouping will do (mismatched clusters too): 3 clusters over the views, one with a single view
    members = np.full((4, 5), -1, dtype=np.int64)
    for v in range(5):
        rows = np.flatnonzero(det.view == v)
        members[:3, v] = rows[:3]
    members[3, 0] = np.flatnonzero(det.view == 0)[0]
    fast, ref = triangulate(det, members), triangulate_numpy(det, members)
    from server.fusion.triangulate import gather

    usable = gather(det, members)[1] > 0
    assert (usable & ~ref.used).sum() >= 3  # leave-one-out dropped views
    np.testing.assert_array_equal(fast.used, ref.used)
    np.testing.assert_array_equal(fast.valid, ref.valid)
    assert not fast.valid[3].any() and fast.valid[:3].any()
    np.testing.assert_allclose(fast.xyz_m, ref.xyz_m, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fast.cov_m2, ref.cov_m2, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(fast.reproj_err, ref.reproj_err, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(fast.conf, ref.conf, rtol=1e-14)


def test_normalised_covariances_are_jacobian_sandwiches_of_the_floored_pixel_covariances() -> None:
    from api.covariance import from_wire
    from server.fusion.detections import MIN_KEYPOINT_VAR_PX2, undistort_jacobian

    cams = ring_cameras(3, distortion=True)
    fs = frameset_for(cams, scene_bodies(walkers(2), 0.1)[:, :17], 0.0, 0, np.random.default_rng(4), noise_px=2.0)
    det = stack_detections(fs, cams)
    for v, sid in enumerate(det.sensor_ids):
        rows = det.view == v
        percepts = fs.views[sid].percepts.persons
        uv = np.stack([p.uv_px for p in percepts])
        cov_px = from_wire(np.stack([p.cov_px2 for p in percepts]), MIN_KEYPOINT_VAR_PX2)
        Jac = undistort_jacobian(cams[sid], uv)
        np.testing.assert_allclose(det.cov_n[rows], Jac @ cov_px @ np.swapaxes(Jac, -1, -2), rtol=1e-12)
