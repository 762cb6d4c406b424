"""The simulated detector: occlusion, noise, confidences, swaps, false positives, ground truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from api.camera import CameraModel
from api.joints import COCO_FLIP, N_COCO, B
from edge_client.sim import NoiseModel, SimObservation, World
from edge_client.sim.bodies import PoseParams, pose_joints, sample_bones
from edge_client.sim.observe import (
    box_occlusion,
    head_self_occlusion,
    joint_sigma_px,
    observe_frame,
    person_occlusion,
)
from edge_client.sim.scenes import BUILTIN_INTRINSICS, SimCamera, look_at

QUIET = NoiseModel(dropout_p=0.0, swap_p=0.0, miss_p=0.0, false_positive_p=0.0, second_candidate_p=0.0)


def _camera(center=(0.0, 0.0, 2.5), target=(4.0, 0.0, 1.0), index: int = 0) -> SimCamera:
    T = look_at(np.asarray(center, float), np.asarray(target, float))
    return SimCamera(f"cam_{index}", index, BUILTIN_INTRINSICS, T, CameraModel(BUILTIN_INTRINSICS, T))


def _people(xys, heading: float = np.pi) -> np.ndarray:
    n = len(xys)
    bones = sample_bones(np.random.default_rng(2), n)
    p = PoseParams(np.asarray(xys, float), np.full(n, heading), np.zeros(n), np.zeros(n), np.zeros(n))
    return pose_joints(bones, p)


NO_BOXES = np.zeros((0, 6))


def _observe(
    cam: SimCamera, X: np.ndarray, frame: int, boxes: np.ndarray = NO_BOXES, noise: NoiseModel = QUIET
) -> SimObservation:
    return observe_frame(cam, 0.0, frame, X, X, np.arange(X.shape[0]), boxes, 0, noise)


def test_box_occlusion_slab_test() -> None:
    c = np.zeros(3)
    box = np.array([[1.0, -0.5, -0.5, 1.5, 0.5, 0.5]])
    pts = np.array([[3.0, 0.0, 0.0], [3.0, 2.0, 0.0], [0.5, 0.0, 0.0], [1.2, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(box_occlusion(c, pts, box), [True, False, False, True, False])
    assert box_occlusion(c, pts, np.zeros((0, 6))).shape == (5,)


def test_a_person_in_front_hides_the_one_behind() -> None:
    cam = _camera(center=(0.0, 0.0, 1.2), target=(4.0, 0.0, 1.2))
    X = _people([(2.0, 0.0), (4.0, 0.0), (3.0, 2.5)])
    hidden = person_occlusion(cam.model.center_world_m, X[:, :N_COCO], X)
    assert not hidden[0].any()
    assert hidden[1, [B["nose"], B["l_hip"], B["r_shoulder"]]].all()
    assert not hidden[2].any()


def test_a_box_between_camera_and_person_lowers_confidences() -> None:
    cam = _camera()
    X = _people([(4.0, 0.0)])
    table = np.array([[3.3, -1.0, 0.0, 3.6, 1.0, 1.1]])  # hides the legs, not the head
    free = [_observe(cam, X, f) for f in range(60)]
    hid = [_observe(cam, X, f, table) for f in range(60)]
    legs = [B["l_knee"], B["r_knee"], B["l_ankle"], B["r_ankle"]]
    assert hid[0].gt_occluded[0, legs].all() and not hid[0].gt_occluded[0, B["nose"]]
    assert not free[0].gt_occluded.any()

    def leg_conf(obs):
        return np.array([o.candidates[0].conf[legs, 0] for o in obs if o.candidates])

    c_free, c_hid = leg_conf(free), leg_conf(hid)
    assert c_free.min() >= 0.3 and c_hid.max() <= 0.35
    assert c_hid.mean() < 0.5 * c_free.mean()
    assert (c_hid == 0).mean() > 0.15  # some occluded joints go missing
    # …and the occluded ones that remain are noisier.
    err_free = np.concatenate([np.linalg.norm(o.candidates[0].uv_px[legs, 0] - o.gt_uv_px[0, legs], axis=-1)
                               for o in free])
    err_hid = np.concatenate([
        np.linalg.norm(o.candidates[0].uv_px[legs, 0] - o.gt_uv_px[0, legs], axis=-1)[
            o.candidates[0].conf[legs, 0] > 0
        ]
        for o in hid
        if o.candidates
    ])
    assert np.median(err_hid) > 2.0 * np.median(err_free)


def test_mostly_hidden_people_are_missed_more_often() -> None:
    cam = _camera()
    X = _people([(4.0, 0.0)])
    wall = np.array([[3.3, -1.0, 0.0, 3.6, 1.0, 1.45]])  # only head and shoulders show
    obs = [_observe(cam, X, f, wall) for f in range(200)]
    frac = obs[0].gt_occluded[0].mean()
    assert frac > 0.5
    missed = np.mean([not o.candidates for o in obs])
    expected = QUIET.occluded_miss_gain * frac**2
    assert 0.5 * expected < missed < 1.5 * expected
    assert all(_observe(cam, X, f).candidates for f in range(200))


def test_pixel_noise_matches_the_configured_sigma() -> None:
    cam = _camera()
    X = _people([(4.5, 0.3)])
    noise = replace(QUIET, sigma_base_px=2.5, sigma_per_m_px=0.2)
    obs = [_observe(cam, X, f, noise=noise) for f in range(400)]
    err = np.stack([o.candidates[0].uv_px[:, 0] - o.gt_uv_px[0] for o in obs])  # (F, 17, 2)
    depth = cam.model.world_to_camera(X[0, :N_COCO])[:, 2]
    sigma = joint_sigma_px(noise, depth, np.zeros(N_COCO), np.zeros(N_COCO, bool))
    assert np.all((sigma > 3.0) & (sigma < 3.6))
    np.testing.assert_allclose(err.std(axis=(0, 2)).mean(), sigma.mean(), rtol=0.08)
    assert np.abs(err.mean(axis=0)).max() < 0.6  # unbiased


def test_blur_and_distance_raise_sigma_up_to_the_cap() -> None:
    nm = NoiseModel()
    s = joint_sigma_px(nm, np.array([1.0, 8.0, 3.0, 3.0]), np.array([0.0, 0.0, 20.0, 0.0]),
                       np.array([False, False, False, True]))
    assert s[0] < s[1] <= nm.sigma_max_px and s[2] == nm.sigma_max_px
    assert s[3] == pytest.approx(nm.occluded_sigma_factor * (nm.sigma_base_px + 3 * nm.sigma_per_m_px))


def test_confidences_lower_for_far_people() -> None:
    cam = _camera(target=(8.0, 0.0, 1.0))
    near, far = _people([(4.0, 0.0)]), _people([(10.0, 0.0)])

    def mean_conf(X):
        obs = [_observe(cam, X, f) for f in range(20)]
        assert all(o.gt_visible.all() for o in obs)
        return np.mean([o.candidates[0].conf[:, 0] for o in obs])

    c_near, c_far = mean_conf(near), mean_conf(far)
    assert c_near > c_far + 0.1
    assert 0.3 <= c_far and c_near <= 0.95


def test_swaps_put_the_partner_on_top_and_the_truth_second() -> None:
    cam = _camera()
    X = _people([(4.0, 0.0)])
    o = _observe(cam, X, 0, noise=replace(QUIET, swap_p=1.0))
    c = o.candidates[0]
    flip = np.array(COCO_FLIP)
    sided = flip != np.arange(N_COCO)
    assert o.candidate_swapped[0, sided].all() and not o.candidate_swapped[0, ~sided].any()
    top_err = np.linalg.norm(c.uv_px[sided, 0] - o.gt_uv_px[0, flip[sided]], axis=-1)
    second_err = np.linalg.norm(c.uv_px[sided, 1] - o.gt_uv_px[0, sided], axis=-1)
    assert np.median(top_err) < 10 and np.median(second_err) < 10
    assert np.all(c.conf[sided, 1] < c.conf[sided, 0]) and np.all(c.conf[sided, 1] > 0)


def test_false_positives_are_marked_minus_one() -> None:
    cam = _camera()
    X = _people([(4.0, 0.0)])
    o = _observe(cam, X, 3, noise=replace(QUIET, false_positive_p=1.0))
    assert sorted(o.candidate_person_ids.tolist()) == [-1, 0]
    fp = o.candidates[int(np.flatnonzero(o.candidate_person_ids == -1)[0])]
    assert fp.conf[:, 0].max() <= 0.55


def test_people_partly_out_of_frame_are_clipped() -> None:
    cam = _camera()
    X = _people([(2.0, 1.2)])  # close and to the left: partly outside the image
    o = _observe(cam, X, 0)
    assert 0 < o.gt_in_image[0].sum() < N_COCO
    c = o.candidates[0]
    out = ~o.gt_in_image[0]
    assert np.all(c.conf[out] == 0)
    w, h = BUILTIN_INTRINSICS.width_px, BUILTIN_INTRINSICS.height_px
    assert np.all((c.uv_px[..., 0] >= 0) & (c.uv_px[..., 0] <= w - 1))
    assert np.all((c.uv_px[..., 1] >= 0) & (c.uv_px[..., 1] <= h - 1))


def test_world_observations_are_consistent_and_reproducible() -> None:
    w = World("room", 6, seed=21, n_cameras=6)
    n_swaps = n_fp = n_cand = 0
    for f in range(0, 900, 7):
        t = f / 30.0
        for cam_id in w.cameras:
            o = w.observe(cam_id, t, f)
            assert o.gt_uv_px.shape == (6, N_COCO, 2) and o.gt_visible.shape == (6, N_COCO)
            np.testing.assert_array_equal(o.gt_person_ids, w.person_ids)
            np.testing.assert_array_equal(o.gt_xyz_world_m, w.joints_world_m(t))
            assert len(o.candidates) == len(o.candidate_person_ids) == o.candidate_swapped.shape[0]
            scores = [c.score for c in o.candidates]
            assert scores == sorted(scores, reverse=True)
            for c, pid in zip(o.candidates, o.candidate_person_ids, strict=True):
                assert c.uv_px.shape == (N_COCO, 2, 2) and c.conf.shape == (N_COCO, 2)
                assert np.all(c.conf[:, 0] >= c.conf[:, 1]) and np.all((c.conf >= 0) & (c.conf <= 1))
                valid = c.conf[:, 0] > 0
                pts = c.uv_px[valid, 0]
                assert np.all(pts >= c.box_px[:2] - 1e-9) and np.all(pts <= c.box_px[2:] + 1e-9)
                if pid >= 0:
                    # Visible, unswapped joints: near the truth with a confident top candidate.
                    k = o.candidate_person_ids.tolist().index(pid)
                    ok = o.gt_visible[pid] & valid & ~o.candidate_swapped[k]
                    err = np.linalg.norm(c.uv_px[ok, 0] - o.gt_uv_px[pid, ok], axis=-1)
                    assert np.all(err < 25.0)
                    assert np.all(c.conf[ok, 0] >= 0.3)
                else:
                    n_fp += 1
            n_swaps += int(o.candidate_swapped.any(axis=1).sum())
            n_cand += len(o.candidates)
    assert n_cand > 500 and n_swaps > 0 and n_fp > 0
    a = w.observe("cam_1", 3.0, 90)
    b = World("room", 6, seed=21, n_cameras=6).observe("cam_1", 3.0, 90)
    c = w.observe("cam_2", 3.0, 90)
    assert all(np.array_equal(x.uv_px, y.uv_px) for x, y in zip(a.candidates, b.candidates, strict=True))
    # Another camera draws other noise for the same frame.
    pid = int(a.candidate_person_ids[0])
    if pid in c.candidate_person_ids.tolist():
        ea = a.candidates[0].uv_px[:, 0] - a.gt_uv_px[pid]
        ec = c.candidates[c.candidate_person_ids.tolist().index(pid)].uv_px[:, 0] - c.gt_uv_px[pid]
        assert not np.allclose(ea, ec)


def test_the_own_head_hides_the_face_from_behind_and_the_far_ear_from_the_side() -> None:
    cam = _camera(center=(0.0, 0.0, 1.6), target=(4.0, 0.0, 1.5))
    C = cam.model.center_world_m
    face = [B["nose"], B["l_eye"], B["r_eye"]]
    towards, away, left_side = (_people([(4.0, 0.0)], heading=h) for h in (np.pi, 0.0, np.pi / 2))
    assert not head_self_occlusion(C, towards)[0].any()
    assert head_self_occlusion(C, away)[0, face].all()
    # Facing +y, the body's left is -x, towards the camera: the right ear is the far one.
    side = head_self_occlusion(C, left_side)[0]
    assert side[B["r_ear"]] and not side[B["l_ear"]] and not side[face].any()


def test_an_empty_world_observes_nothing_but_false_positives() -> None:
    w = World("room", 0, seed=1, noise=replace(QUIET, false_positive_p=1.0))
    assert w.joints_world_m(3.0).shape == (0, 19, 3)
    o = w.observe("cam_0", 3.0, 90)
    assert o.gt_uv_px.shape == (0, N_COCO, 2)
    assert o.candidate_person_ids.tolist() == [-1]
