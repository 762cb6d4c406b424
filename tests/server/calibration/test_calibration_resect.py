from __future__ import annotations

import numpy as np
import pytest
from synthetic import perfect_frameset

from edge_client.sim import World
from server.calibration.config import CalibrationSettings
from server.calibration.engine import CalibrationEngine
from server.calibration.lie import angle_deg, invert, so3_exp
from server.calibration.refine import rigid_alignment_errors, umeyama
from server.calibration.resect import (
    Pairs,
    candidate_pairs,
    more_inliers,
    pair_errors,
    persons_without,
    plausible,
    resect,
)
from server.calibration.run import CalibrationRun
from smartedge.bench.calib import perturb

RATE_HZ = 5.0
SEEN = ("cam_11", "cam_12", "cam_13", "cam_15", "cam_19", "cam_3", "cam_5", "cam_8", "cam_9")


@pytest.fixture(scope="module")
def world() -> World:
    return World("lab", 2, 3)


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


def test_resection_needs_pairs_from_enough_frames() -> None:
    one = Pairs(np.zeros((2, 17, 3)), np.zeros((2, 17, 2)), np.ones((2, 17), dtype=bool), np.arange(2),
                np.zeros(2, dtype=np.int64))
    assert resect(one, 0.01, np.random.default_rng(0)) is None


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
    xyz = persons_without(xn, conf, T, trusted, 0, focal, 12.0)
    np.testing.assert_allclose(xyz, joints, atol=1e-6)
    mixed = xn.copy()
    mixed[0, 1] = xn[1, 1]  # camera 1's view of person 0 is person 1's detection
    xyz = persons_without(mixed, conf, T, trusted, 0, focal, 12.0)
    assert np.all(np.isnan(xyz[0])) and np.all(np.isfinite(xyz[1]))


def test_candidate_pairs_pair_every_person_of_a_frame_with_every_detection_of_the_camera() -> None:
    from server.calibration.filter import CalibrationDetections

    def det(cameras: list[int]) -> CalibrationDetections:
        n = len(cameras)
        return CalibrationDetections(0.0, np.array(cameras), np.zeros((n, 17, 2)), np.ones((n, 17)),
                                     np.zeros((n, 17, 2, 2)), -np.ones(n, dtype=np.int64))

    frames = [det([0, 1, 1]), det([0, 2])]
    xyz = np.zeros((3, 17, 3))
    pairs = candidate_pairs(xyz, np.array([0, 0, 1]), frames, 1)
    assert pairs.n == 4  # frame 0: 2 persons × 2 detections of camera 1; frame 1: none
    assert sorted(set(pairs.detection.tolist())) == [1, 2] and set(pairs.frame.tolist()) == {0}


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
    assert engine.bundles and engine.bundles[0].solved < len(ids)  # the first solve left it out
    assert [r.camera_id for r in engine.resections] == [far]
    r = engine.resections[0]
    assert r.inliers_before == 0 and r.inliers_after >= settings.resect_min_inliers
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


def test_resection_off_leaves_the_camera_where_it_was(world: World) -> None:
    ids = list(SEEN)
    T_true = {c: world.cameras[c].T_world_camera for c in ids}
    T0 = dict(T_true)
    T0["cam_5"] = offset_pose(T_true["cam_5"], 0.6, 25.0)
    settings = CalibrationSettings(min_queued=10, hypotheses_per_cycle=10, bundle_every_s=6.0, bundle_next_s=4.0,
                                   bundle_min_factors=50, seed=1, resect=False)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T0, settings, "cam_11")
    for f in range(int(12 * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, ids, f, RATE_HZ))
    assert len(engine.bundles) >= 2 and not engine.resections
    np.testing.assert_allclose(engine.T_world_camera[engine.camera_ids.index("cam_5")], T0["cam_5"])
