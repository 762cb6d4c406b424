"""Simulated depth against the geometry it is rendered from."""

from __future__ import annotations

import numpy as np

from api.camera import CameraModel
from api.semantics import CHAIR, FLOOR, TABLE
from edge_client.sim.depth import DepthNoise, box_detections, ray_hits, render_depth
from edge_client.sim.scenes import BUILTIN_INTRINSICS, SimCamera, look_at


def _camera() -> SimCamera:
    T = look_at(np.array([0.0, 0.0, 2.5]), np.array([2.0, 0.0, 0.0]))
    return SimCamera("cam_0", 0, BUILTIN_INTRINSICS, T, CameraModel(BUILTIN_INTRINSICS, T))


def test_ray_hits_floor_box_and_sphere() -> None:
    o = np.array([0.0, 0.0, 2.0])
    dirs = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    boxes = np.array([[0.8, -0.5, 0.0, 1.5, 0.5, 1.5]])
    t, cls = ray_hits(o, dirs, boxes, np.array([TABLE]), np.array([[5.0, 0.0, 2.0]]), 3.0)
    np.testing.assert_allclose(t, [2.0, 0.8, 5.0 - 0.13])
    assert cls.tolist() == [FLOOR, TABLE, 10]


def test_clean_depth_lands_on_the_floor_and_noise_is_bounded() -> None:
    cam = _camera()
    clean = DepthNoise(sigma_a_m=0, sigma_b_per_m=0, missing_p=0, label_flip_p=0, stride_px=16)
    f = render_depth(cam, np.zeros((0, 6)), np.zeros(0, np.int64), np.zeros((0, 3)), 2.8, 0, 0, clean)
    ok = f.depth_m > 0
    xyz = (f.rays_z1[ok] * f.depth_m[ok, None]) @ cam.T_world_camera[:3, :3].T + cam.T_world_camera[:3, 3]
    floor = f.true_class[ok] == FLOOR
    assert floor.mean() > 0.5 and np.abs(xyz[floor, 2]).max() < 1e-4
    noisy = render_depth(cam, np.zeros((0, 6)), np.zeros(0, np.int64), np.zeros((0, 3)), 2.8, 0, 0,
                         DepthNoise(stride_px=16))
    both = ok & (noisy.depth_m > 0)
    err = noisy.depth_m[both] - f.depth_m[both]
    assert 0.0 < np.std(err) < 0.05 and 0.02 < 1 - (noisy.depth_m > 0)[ok].mean() < 0.09
    agree = noisy.seg_prob.argmax(-1)[both] == f.true_class[both]
    assert 0.8 < agree.mean() < 0.97  # 10 % label flips


def test_box_detections_cover_the_projected_box() -> None:
    cam = _camera()
    boxes = np.array([[1.8, -0.3, 0.0, 2.2, 0.3, 0.9]])
    dets = box_detections(cam, boxes, np.array([CHAIR]), (CHAIR,))
    assert len(dets) == 1
    (x0, y0, x1, y1), c, _ = dets[0]
    uv = cam.model.project(np.array([[2.0, 0.0, 0.45]]))[0]
    assert c == CHAIR and x0 < uv[0] < x1 and y0 < uv[1] < y1
