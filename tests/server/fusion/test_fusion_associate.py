"""Association: two people crossing, the depth segment, seeding from tracks."""

from __future__ import annotations

import numpy as np
from fusion_synth import frameset_for, posed_body, ring_cameras

from server.fusion.associate import associate, epipolar_distances
from server.fusion.detections import stack_detections


def _truth(det, bodies_coco) -> np.ndarray:
    """Ground-truth person of every detection (by nearest projected nose)."""
    out = np.empty(det.n, dtype=np.int64)
    for n in range(det.n):
        cam = det.cameras[det.view[n]]
        d = [np.nanmean(np.linalg.norm(cam.project(b) - det.uv_px[n], axis=1)) for b in bodies_coco]
        out[n] = int(np.argmin(d))
    return out


def _crossing(t: float) -> np.ndarray:
    a = posed_body(t, np.array([-1.0, -0.3]), np.array([1.0, 0.3]))
    b = posed_body(t, np.array([1.0, -0.3]), np.array([-1.0, 0.3]))
    return np.stack([a, b])[:, :17]


def test_two_people_crossing_are_associated_correctly() -> None:
    cams = ring_cameras(4)
    rng = np.random.default_rng(0)
    for t in np.linspace(0.0, 2.0, 21):  # they pass each other at t = 1 s, 0.3 m apart in y
        bodies = _crossing(t)
        det = stack_detections(frameset_for(cams, bodies, t, 0, rng, noise_px=1.0), cams)
        truth = _truth(det, bodies)
        assoc = associate(det, np.ones(det.n, bool))
        assert assoc.members.shape[0] == 2, t
        for row in assoc.members:
            people = truth[row[row >= 0]]
            assert np.all(people == people[0]), t
        assert (assoc.members >= 0).sum() == det.n


def test_depth_segment_only_shrinks_distances_where_it_should() -> None:
    cams = ring_cameras(3)
    bodies = _crossing(0.3)
    rng = np.random.default_rng(1)
    plain = stack_detections(frameset_for(cams, bodies, 0.0, 0, rng, noise_px=0.0), cams)
    with_depth = stack_detections(frameset_for(cams, bodies, 0.0, 0, np.random.default_rng(1),
                                               noise_px=0.0, depth=True), cams)
    valid = plain.conf >= 0.3
    D0 = epipolar_distances(plain, valid)
    D1 = epipolar_distances(with_depth, valid)
    truth = _truth(plain, bodies)
    same = (truth[:, None] == truth[None, :]) & np.isfinite(D0)
    other = (truth[:, None] != truth[None, :]) & np.isfinite(D0)
    # correct pairs: both ~0; wrong pairs: the segment never brings them closer than the line
    assert D0[same].max() < 1e-6 and D1[same].max() < 1e-6
    assert np.all(D1[other] >= D0[other] - 1e-12)


def test_depth_resolves_people_on_the_same_epipolar_line() -> None:
    # Two cameras; the second person stands behind the first along camera 0's optical axis, so
    # in camera 0 they project on nearly the same epipolar lines of camera 1's detections.
    cams = dict(list(ring_cameras(4).items())[:2])
    c0 = list(cams.values())[0]
    ray = np.array([0.0, 0.0, 1.0]) - c0.center_world_m
    ray[2] = 0.0
    ray /= np.linalg.norm(ray)
    front = posed_body(0.0, (c0.center_world_m[:2] + 3.0 * ray[:2]), np.zeros(2))
    back = posed_body(0.0, (c0.center_world_m[:2] + 4.0 * ray[:2]), np.zeros(2))
    bodies = np.stack([front, back])[:, :17]
    det = stack_detections(frameset_for(cams, bodies, 0.0, 0, np.random.default_rng(0),
                                        noise_px=0.0, depth=True), cams)
    truth = _truth(det, bodies)
    valid = det.conf >= 0.3
    D = epipolar_distances(det, valid)
    for n in range(det.n):
        for m in range(det.n):
            if np.isfinite(D[n, m]) and truth[n] != truth[m]:
                assert D[n, m] > 0.05


def test_seeding_from_tracks_uses_predictions() -> None:
    cams = ring_cameras(4)
    bodies = _crossing(1.0)  # the closest moment
    det = stack_detections(frameset_for(cams, bodies, 1.0, 0, np.random.default_rng(2), noise_px=1.0), cams)
    truth = _truth(det, bodies)
    pred = bodies + np.array([0.03, 0.0, 0.0])  # predictions 3 cm off
    assoc = associate(det, np.ones(det.n, bool), pred_xyz_world=pred)
    assert sorted(assoc.track_seed.tolist()) == [0, 1]
    for row, seed in zip(assoc.members, assoc.track_seed, strict=True):
        assert np.all(truth[row[row >= 0]] == seed)


def test_compiled_epipolar_distances_and_seed_costs_equal_numpy() -> None:
    from server.fusion.associate import epipolar_distances_numpy, seed_costs, seed_costs_numpy

    cams = ring_cameras(5)
    bodies = np.stack([_crossing(0.3)[0], _crossing(0.3)[1], _crossing(0.9)[0]])[:, :17]
    fs = frameset_for(cams, bodies, 0.0, 0, np.random.default_rng(1), noise_px=2.0)
    det = stack_detections(fs, cams)
    rng = np.random.default_rng(2)
    valid = (det.conf >= 0.3) & (rng.random(det.conf.shape) > 0.3)
    valid[:, :3] = det.conf[:, :3] >= 0.3
    valid[0, 3:] = False  # 3 joints: just enough
    valid[1, 2:] = False  # 2 joints: no evidence
    D, ref = epipolar_distances(det, valid), epipolar_distances_numpy(det, valid)
    np.testing.assert_array_equal(np.isinf(D), np.isinf(ref))
    assert np.isinf(D[1]).all() and np.isfinite(D[0]).any()
    np.testing.assert_allclose(D[np.isfinite(D)], ref[np.isfinite(ref)], rtol=1e-12, atol=1e-15)
    pred = bodies + rng.normal(0.0, 0.05, bodies.shape)
    pred[0, :5] = np.nan  # joints a track lacks
    pred[2] = cams["cam00"].center_world_m  # at a camera: behind or degenerate for it
    S, S_ref = seed_costs(det, valid, pred), seed_costs_numpy(det, valid, pred)
    np.testing.assert_array_equal(np.isinf(S), np.isinf(S_ref))
    assert np.isfinite(S).any() and np.isinf(S).any()
    np.testing.assert_allclose(S[np.isfinite(S)], S_ref[np.isfinite(S_ref)], rtol=1e-12, atol=1e-15)
