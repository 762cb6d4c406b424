"""The simulated world: determinism, bodies, motion limits, camera files."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from api.camera import Extrinsics, Intrinsics
from api.joints import BONE_PAIRS, B
from edge_client.sim import World
from edge_client.sim.bodies import HEIGHT_RANGE_M, PoseParams, pose_joints, sample_bones

REPO = Path(__file__).resolve().parents[3]
TIMES = np.arange(0.0, 240.0, 0.37)


def _bone_lengths(X: np.ndarray) -> np.ndarray:
    return np.linalg.norm(X[..., BONE_PAIRS[:, 0], :] - X[..., BONE_PAIRS[:, 1], :], axis=-1)


def test_same_seed_same_world_whatever_the_query_order() -> None:
    a, b = World("room", 6, seed=11), World("room", 6, seed=11)
    forward = np.stack([a.joints_world_m(t) for t in TIMES])
    # b is asked far ahead first, then backwards: lazy planning must not change anything.
    b.joints_world_m(float(TIMES[-1]))
    backward = np.stack([b.joints_world_m(t) for t in TIMES[::-1]])[::-1]
    assert np.array_equal(forward, backward)
    assert np.array_equal(a.person_ids, b.person_ids)
    oa, ob = a.observe("cam_2", 50.0, 1500), b.observe("cam_2", 50.0, 1500)
    assert np.array_equal(oa.candidate_person_ids, ob.candidate_person_ids)
    for ca, cb in zip(oa.candidates, ob.candidates, strict=True):
        assert np.array_equal(ca.uv_px, cb.uv_px) and np.array_equal(ca.conf, cb.conf)
        assert np.array_equal(ca.box_px, cb.box_px) and ca.score == cb.score


def _digest(w: World) -> str:
    X = np.stack([w.joints_world_m(t) for t in (300.0, 61.5, 7.25, 0.0)][::-1])
    o = w.observe("cam_3", 61.5, 1845)
    parts = [X.tobytes(), o.candidate_person_ids.tobytes()]
    parts += [c.uv_px.tobytes() + c.conf.tobytes() + c.box_px.tobytes() for c in o.candidates]
    return hashlib.sha256(b"".join(parts)).hexdigest()


def test_same_seed_agrees_across_processes() -> None:
    code = textwrap.dedent(
        """
        from edge_client.sim import World
        from tests.edge_client.sim.test_sim_world import _digest
        print(_digest(World("room", 6, seed=5)))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == _digest(World("room", 6, seed=5))


def test_different_seeds_differ() -> None:
    a, b = World("room", 4, seed=1), World("room", 4, seed=2)
    assert not np.allclose(a.joints_world_m(10.0), b.joints_world_m(10.0))
    assert not np.allclose(a.bone_lengths_m, b.bone_lengths_m)


def test_bone_lengths_constant_over_time_and_heights_in_range() -> None:
    w = World("room", 6, seed=3)
    X = np.stack([w.joints_world_m(t) for t in TIMES])  # (T, P, 19, 3)
    L = _bone_lengths(X)
    np.testing.assert_allclose(L, np.broadcast_to(w.bone_lengths_m, L.shape), atol=1e-9)
    assert np.all((w.heights_m >= HEIGHT_RANGE_M[0]) & (w.heights_m <= HEIGHT_RANGE_M[1]))
    assert w.heights_m.std() > 0.02  # varied sizes


def test_sampled_bodies_vary_around_the_table_means() -> None:
    from api.joints import BONE_MEAN_M

    bones = sample_bones(np.random.default_rng(0), 400)
    rel = bones.mean(axis=0) / BONE_MEAN_M
    assert np.all(np.abs(rel - 1) < 0.06)
    assert np.all(bones > 0.3 * BONE_MEAN_M)


def test_people_stay_on_free_floor_apart_and_on_the_ground() -> None:
    w = World("room", 6, seed=4)
    X = np.stack([w.joints_world_m(t) for t in TIMES])
    assert X[..., 2].min() >= 0.0
    np.testing.assert_allclose(X[..., [B["l_ankle"], B["r_ankle"]], 2].min(axis=-1), 0.08, atol=1e-9)
    pelvis_xy = X[:, :, B["pelvis"], :2]
    assert w.scene.is_free(pelvis_xy).all()
    lo, hi = w.scene.bounds_xy_m
    assert np.all(X[..., :2] > lo) and np.all(X[..., :2] < hi)
    d = np.linalg.norm(pelvis_xy[:, :, None] - pelvis_xy[:, None], axis=-1)
    d[:, np.arange(6), np.arange(6)] = np.inf
    assert d.min() > 0.5
    assert (X[..., 2].max(axis=-1) < 2.0).all()


def test_people_walk_turn_towards_their_way_and_stand() -> None:
    w = World("room", 3, seed=8)
    ts = np.arange(0.0, 120.0, 0.1)
    params = [w.pose_params(t) for t in ts]
    speed = np.stack([p.speed_m_s for p in params])
    assert (speed > 0.8).any(axis=0).all() and (speed < 0.05).any(axis=0).all()
    xy = np.stack([p.xy_m for p in params])
    heading = np.stack([p.heading_rad for p in params])
    v = np.diff(xy, axis=0) / 0.1
    fast = np.linalg.norm(v, axis=-1) > 0.5
    walk_dir = np.arctan2(v[..., 1], v[..., 0])
    err = np.angle(np.exp(1j * (walk_dir - heading[:-1])))
    assert np.abs(err[fast]).max() < 0.05  # walking forwards


def test_some_people_sit_with_hips_and_knees_at_chair_height() -> None:
    w = World("room", 6, seed=2, sit_fraction=1.0)
    seated = []
    for t in np.arange(0.0, 400.0, 1.0):
        p = w.pose_params(t)
        if (p.sit > 0.999).any():
            X = w.joints_world_m(t)
            seated.append(X[p.sit > 0.999])
    assert seated, "nobody sat down in 400 s"
    S = np.concatenate(seated)
    hips_z = S[:, [B["l_hip"], B["r_hip"]], 2]
    knees_z = S[:, [B["l_knee"], B["r_knee"]], 2]
    np.testing.assert_allclose(hips_z, knees_z, atol=1e-3)  # thighs level
    assert np.all((hips_z > 0.4) & (hips_z < 0.7))


def test_pose_params_drive_limbs() -> None:
    bones = sample_bones(np.random.default_rng(1), 1)
    still = PoseParams(np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.full(1, 1.0), np.zeros(1))
    walk = PoseParams(np.zeros((1, 2)), np.zeros(1), np.full(1, 1.3), np.full(1, 0.5 * np.pi), np.zeros(1))
    Xs, Xw = pose_joints(bones, still), pose_joints(bones, walk)
    # Standing: feet under the hips. Walking at phase π/2: left foot ahead, right behind.
    assert abs(Xs[0, B["l_ankle"], 0]) < 1e-9
    assert Xw[0, B["l_ankle"], 0] > 0.1 > -0.1 > Xw[0, B["r_ankle"], 0]
    assert Xw[0, B["l_wrist"], 0] < Xw[0, B["r_wrist"], 0]  # arms swing against the legs


def test_camera_file_dict_is_a_valid_camera_file() -> None:
    w = World("room", 2, seed=0, n_cameras=5)
    assert list(w.cameras) == [f"cam_{i}" for i in range(5)]
    d = w.camera_file_dict("cam_4")
    assert set(d) == {"intrinsics", "T_world_camera"}
    assert Intrinsics(**d["intrinsics"]) == w.cameras["cam_4"].intrinsics
    np.testing.assert_array_equal(Extrinsics(T_world_camera=d["T_world_camera"]).matrix(),
                                  w.cameras["cam_4"].T_world_camera)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown scene"):
        World("garden", 2)
    with pytest.raises(ValueError, match="1–16"):
        World("room", 2, n_cameras=17)
    with pytest.raises(FileNotFoundError):
        World("lab", 2, data_dir="/nonexistent")
    with pytest.raises(ValueError, match="seed"):
        World("room", 2, seed=-1)
    w = World("room", 2, n_cameras=4)
    with pytest.raises(KeyError, match="cam_9"):
        w.observe("cam_9", 0.0, 0)
    with pytest.raises(ValueError, match="frame_index"):
        w.observe("cam_1", 0.0, -1)


def test_prefetched_frames_observe_exactly_what_single_frames_do() -> None:
    plain, batched = World("room", 5, seed=3, n_cameras=4), World("room", 5, seed=3, n_cameras=4)
    times_s = [10.0 + k / 30.0 for k in range(12)]
    batched.prefetch(times_s[:8])  # the last four are not prefetched: computed on the spot
    for k, t in enumerate(times_s):
        a, b = plain.observe("cam_2", t, k), batched.observe("cam_2", t, k)
        np.testing.assert_array_equal(a.gt_xyz_world_m, b.gt_xyz_world_m)
        np.testing.assert_array_equal(a.gt_uv_px, b.gt_uv_px)
        # The candidates' noise σ grows with the motion streak (t vs t − exposure): equal only
        # if the prefetch got both instants right.
        assert [c.uv_px.tolist() for c in a.candidates] == [c.uv_px.tolist() for c in b.candidates]
