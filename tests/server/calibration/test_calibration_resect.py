from __future__ import annotations

import numpy as np
import pytest
from shared_data import lab_world
from synthetic import perfect_frameset

from edge_client.sim import World
from server.calibration.config import CalibrationSettings
from server.calibration.engine import CalibrationEngine
from server.calibration.lie import angle_deg, invert, so3_exp
from server.calibration.refine import rigid_alignment_errors, umeyama
from server.calibration.resect import (
    Pairs,
    best_pairs,
    candidate_pairs,
    more_inliers,
    pair_errors,
    persons_without,
    plausible,
    resect,
    solve_pnp,
)
from server.calibration.run import CalibrationRun
from smartedge.bench.calib import perturb

RATE_HZ = 5.0
SEEN = ("cam_11", "cam_12", "cam_13", "cam_15", "cam_19", "cam_3", "cam_5", "cam_8", "cam_9")


@pytest.fixture(scope="module")
def world() -> World:
    return lab_world(2, 3)


def offset_pose(T: np.ndarray, moved_m: float, turned_deg: float) -> np.ndarray:
    """T (4, 4) moved moved_m along (1, 1, 0) and turned turned_deg about (0, 1, 1) (world axes)."""
    out = T.copy()
    out[:3, 3] += moved_m * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    out[:3, :3] = so3_exp(np.radians(turned_deg) * np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)) @ T[:3, :3]
    return out


def _project(T_world_camera: np.ndarray, X: np.ndarray) -> np.ndarray:
    T_cw = invert(T_world_camera[None])[0]
    pc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    return pc[..., :2] / pc[..., 2:3]


def _two_person_pairs(world: World, camera: str, seconds: float) -> tuple[Pairs, int]:
    """Every (true person, exact projection of a person) pair of `camera` over `seconds` at RATE_HZ:
    half of them pair a detection with the other person. Returns the pairs and the detections."""
    T = world.cameras[camera].T_world_camera
    X, x, fr, det = [], [], [], []
    n_det = 0
    for f in range(int(seconds * RATE_HZ)):
        joints = world.joints_world_m(f / RATE_HZ)[:, :17]  # (persons, 17, 3)
        uv = _project(T, joints)
        for d in range(len(joints)):
            for p in range(len(joints)):
                X.append(joints[p])
                x.append(uv[d])
                fr.append(f)
                det.append(n_det + d)
        n_det += len(joints)
    X_, x_ = np.array(X), np.array(x)
    return Pairs(X_, x_, np.ones(X_.shape[:2], dtype=bool), np.array(det), np.array(fr)), n_det


def test_resection_finds_the_pose_among_wrong_pairs(world: World) -> None:
    pairs, n_det = _two_person_pairs(world, "cam_5", 20.0)
    found = resect(pairs, 12.0 / 1000.0, np.random.default_rng(0))
    assert found is not None
    d = invert(world.cameras["cam_5"].T_world_camera[None]) @ found.T_world_camera[None]
    assert np.linalg.norm(d[0, :3, 3]) < 1e-6 and angle_deg(d[:, :3, :3])[0] < 1e-4
    # Persons in front of the camera and within the gate: every detection, through its own person.
    errors = pair_errors(found.T_world_camera, pairs)
    assert found.inliers == np.unique(pairs.detection[np.isfinite(errors)]).size > 0.5 * n_det


def test_resection_needs_pairs_from_enough_frames(world: World) -> None:
    pairs, _ = _two_person_pairs(world, "cam_5", 20.0)
    two_frames = np.flatnonzero(pairs.frame < 2)  # 8 usable pairs, 2 frames: no sample of 3 frames
    sub = Pairs(pairs.xyz_world_m[two_frames], pairs.xn[two_frames], pairs.valid[two_frames],
                pairs.detection[two_frames], pairs.frame[two_frames])
    assert sub.n == 8 and resect(sub, 0.012, np.random.default_rng(0)) is None


def test_resection_only_returns_poses_it_may_accept(world: World) -> None:
    pairs, _ = _two_person_pairs(world, "cam_5", 20.0)
    assert resect(pairs, 0.012, np.random.default_rng(0), accept=lambda T: False) is None


def test_best_pairs_keep_one_person_per_detection() -> None:
    errors = np.array([0.5, 0.2, 3.0, 0.1, np.inf])
    detection = np.array([0, 0, 1, 2, 2])
    assert best_pairs(errors, detection, 1.0).tolist() == [1, 3]  # detection 1: none within the gate


def test_pnp_refuses_degenerate_points_instead_of_raising() -> None:
    line = np.stack([np.linspace(0, 1, 6), np.zeros(6), np.full(6, 3.0)], axis=1)  # collinear
    assert solve_pnp(line, line[:, :2] / line[:, 2:]) is None
    assert solve_pnp(line[:3], line[:3, :2]) is None  # fewer than 4
    bad = line.copy()
    bad[0, 0] = np.nan
    assert solve_pnp(bad, np.zeros((6, 2))) is None


def test_adoption_needs_enough_and_clearly_more_detections_and_a_plausible_pose() -> None:
    assert more_inliers(60, 0, 30, 1.5) and more_inliers(60, 40, 30, 1.5)
    assert not more_inliers(20, 0, 30, 1.5)  # too few
    assert not more_inliers(55, 40, 30, 1.5)  # not clearly more than the current pose explains
    T0 = np.eye(4)
    assert plausible(offset_pose(T0, 1.5, 40.0), T0, 2.0, 60.0)
    assert not plausible(offset_pose(T0, 2.5, 10.0), T0, 2.0, 60.0)
    assert not plausible(offset_pose(T0, 0.5, 78.0), T0, 2.0, 60.0)


def test_persons_are_triangulated_without_the_camera_and_mixed_ones_dropped(world: World) -> None:
    ids = list(SEEN)
    T = np.stack([world.cameras[c].T_world_camera for c in ids])
    joints = world.joints_world_m(3.0)[:, :17]
    xn = np.stack([_project(T[c], joints) for c in range(len(ids))], axis=1)  # (persons, C, 17, 2)
    conf = np.ones(xn.shape[:3])
    focal = np.full(len(ids), 1000.0)
    trusted = np.ones(len(ids), dtype=bool)
    own_view_wrong = xn.copy()
    own_view_wrong[:, 0] += 0.2  # the resected camera's own views do not take part
    np.testing.assert_allclose(persons_without(own_view_wrong, conf, T, trusted, 0, focal, 12.0), joints, atol=1e-6)
    mixed = xn.copy()
    mixed[0, 1] = xn[1, 1]  # camera 1's view of person 0 is person 1's detection
    xyz = persons_without(mixed, conf, T, trusted, 0, focal, 12.0)
    assert np.all(np.isnan(xyz[0])) and np.all(np.isfinite(xyz[1]))
    # ... unless camera 1 is not trusted: then its views do not take part either.
    untrusted = trusted.copy()
    untrusted[1] = False
    np.testing.assert_allclose(persons_without(mixed, conf, T, untrusted, 0, focal, 12.0), joints, atol=1e-6)


def test_candidate_pairs_pair_every_person_of_a_frame_with_every_detection_of_the_camera() -> None:
    from server.calibration.filter import CalibrationDetections

    def det(cameras: list[int]) -> CalibrationDetections:
        n = len(cameras)
        return CalibrationDetections(0.0, np.array(cameras), np.zeros((n, 17, 2)), np.ones((n, 17)),
                                     np.zeros((n, 17, 2, 2)), -np.ones(n, dtype=np.int64))

    frames = [det([0, 1, 1]), det([0, 2]), det([1, 0])]
    xyz = np.arange(4, dtype=float)[:, None, None] * np.ones((4, 17, 3))  # person p at (p, p, p)
    xyz[3] = np.nan  # not usable (dropped by persons_without)
    pairs = candidate_pairs(xyz, np.array([0, 0, 1, 2]), frames, 1)
    # frame 0: persons 0, 1 × detections 1, 2 of camera 1; frame 1: no detection of it; frame 2: its
    # detection (row 0, id 3 + 2 + 0 = 5) but person 3 is not usable.
    assert pairs.n == 4 and set(pairs.frame.tolist()) == {0}
    assert sorted(zip(pairs.xyz_world_m[:, 0, 0].tolist(), pairs.detection.tolist(), strict=True)) == [
        (0.0, 1), (0.0, 2), (1.0, 1), (1.0, 2)]
    pairs = candidate_pairs(np.zeros((4, 17, 3)), np.array([0, 0, 1, 2]), frames, 1)
    assert sorted(pairs.detection.tolist()) == [1, 1, 2, 2, 5]  # ids count the rows of earlier frames


def test_a_camera_the_association_cannot_reach_is_resected_to_its_pose(world: World) -> None:
    """One camera's guess is 25° / 0.6 m off: its rays miss every person by metres, so it joins no
    hypothesis and the first solve cannot solve it; the resection before the next solve places it."""
    ids = list(SEEN)
    T_true = {c: world.cameras[c].T_world_camera for c in ids}
    T0 = perturb(T_true, "cam_11", 0.02, 1.0, np.random.default_rng(0))
    far = "cam_5"
    T0[far] = offset_pose(T_true[far], 0.6, 25.0)
    settings = CalibrationSettings(min_queued=10, hypotheses_per_cycle=10, bundle_every_s=6.0, bundle_next_s=4.0,
                                   bundle_min_factors=50, seed=1)
    run = CalibrationRun(1, {c: world.cameras[c].model for c in ids}, T0, settings, "cam_11")
    engine = run.engine
    c = engine.camera_ids.index(far)
    for f in range(int(12 * RATE_HZ)):
        run.process(perfect_frameset(world, ids, f, RATE_HZ))
        if engine.resections:
            break
    assert [r.camera_id for r in engine.resections] == [far]
    r = engine.resections[0]
    # Its guess explained none of its detections, and no solve had moved it from there.
    assert r.inliers_before == 0 and r.inliers_after >= settings.resect_min_inliers
    assert r.moved_deg > 20.0
    # Exact keypoints: the rig is right up to the scale the guess sets (refine.match_initial_scale), and
    # the resected camera with it.
    truth = np.stack([T_true[i] for i in engine.camera_ids])
    centres = engine.T_world_camera[:, :3, 3]
    scale, R, t = umeyama(centres, truth[:, :3, 3], with_scale=True)
    assert np.linalg.norm(scale * R @ centres[c] + t - truth[c, :3, 3]) < 0.01
    _, rot = rigid_alignment_errors(engine.T_world_camera, truth)
    assert rot[c] < 0.1
    assert engine.bundles[-1].resected == 1
    # The run's state tells the user which camera was placed so.
    assert {cam.sensor_id: cam.resections for cam in run.state().cameras}[far] == 1
    assert sum(cam.resections for cam in run.state().cameras) == 1


def _far_camera_engine(world: World, **settings: float) -> CalibrationEngine:
    """Engine over SEEN from the truth with cam_5 25° / 0.6 m off, fed 12 s of exact keypoints."""
    ids = list(SEEN)
    T0 = {c: world.cameras[c].T_world_camera for c in ids}
    T0["cam_5"] = offset_pose(T0["cam_5"], 0.6, 25.0)
    quick = dict(min_queued=10, hypotheses_per_cycle=10, bundle_every_s=6.0, bundle_next_s=4.0, bundle_min_factors=50,
                 seed=1)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T0,
                               CalibrationSettings(**{**quick, **settings}), "cam_11")
    for f in range(int(12 * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, ids, f, RATE_HZ))
    return engine


def test_the_end_solve_resects_a_camera_it_left_unreached_and_solves_again(world: World) -> None:
    """A run that ends before any periodic solve (no resection before its end solve): the end solve
    cannot reach cam_5 (25° / 0.6 m off), the resection against the cameras it solved places it, and
    the end solve runs again with it."""
    engine = _far_camera_engine(world, bundle_every_s=None)
    assert not engine.bundles and not engine.resections
    engine.finish()
    assert [r.camera_id for r in engine.resections] == ["cam_5"]
    assert engine.resections[0].inliers_before == 0 and engine.resections[0].moved_deg > 20.0
    final = [b for b in engine.bundles if b.final]
    assert len(final) == 2 * engine.settings.bundle_rounds and final[-1].resected == 1
    # ... the second end solve solved it: a pose and a σ of its own, no longer the initial one.
    assert final[-1].solved == len(engine.camera_ids)
    assert engine.sigma()[1][engine.camera_ids.index("cam_5")] < 0.5 * engine.settings.initial_sigma_deg
    c = engine.camera_ids.index("cam_5")
    truth = np.stack([world.cameras[i].T_world_camera for i in engine.camera_ids])
    centres = engine.T_world_camera[:, :3, 3]
    scale, R, t = umeyama(centres, truth[:, :3, 3], with_scale=True)
    assert np.linalg.norm(scale * R @ centres[c] + t - truth[c, :3, 3]) < 0.01
    _, rot = rigid_alignment_errors(engine.T_world_camera, truth)
    assert rot[c] < 0.1


def test_resection_off_or_too_far_from_the_guess_leaves_the_camera_where_it_was(world: World) -> None:
    for settings in ({"resect": False}, {"resect_max_from_initial_deg": 10.0}):
        engine = _far_camera_engine(world, **settings)
        assert len(engine.bundles) >= 2 and not engine.resections
        c = engine.camera_ids.index("cam_5")
        np.testing.assert_allclose(engine.T_world_camera[c], offset_pose(world.cameras["cam_5"].T_world_camera,
                                                                          0.6, 25.0))


def test_a_good_rig_with_noisy_keypoints_is_left_to_the_solves(world: World) -> None:
    """Simulated detector noise, a 0.05 m / 2° guess, solves from 16 s every 6 s: association reaches
    every camera, and no resection explains 1.5× more than the solves' poses do. (With the first solve
    at 8 s, 40 framesets, that solve put a camera 1.8 m off, and its resection rightly moved it back.)"""
    from edge_client.perception.topdown import TopDownPerception
    from smartedge.bench.calib import sim_frameset

    ids = list(SEEN)
    T0 = perturb({c: world.cameras[c].T_world_camera for c in ids}, "cam_11", 0.05, 2.0, np.random.default_rng(0))
    settings = CalibrationSettings(min_queued=20, hypotheses_per_cycle=20, bundle_every_s=16.0, bundle_next_s=6.0,
                                   bundle_min_factors=50, seed=1)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T0, settings, "cam_11")
    perception = TopDownPerception()
    for f in range(int(36 * RATE_HZ)):
        engine.add_frameset(sim_frameset(world, perception, ids, f, RATE_HZ))
    assert len(engine.bundles) >= 3
    assert not engine.resections
