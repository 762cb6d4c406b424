"""Scenes: room camera layout and lenses, the lab layout and its fitted floor."""

from __future__ import annotations

import numpy as np
import pytest
from shared_data import LAB, needs_lab

from api.joints import N_COCO
from edge_client.sim import World
from edge_client.sim.bodies import PoseParams, pose_joints, sample_bones
from edge_client.sim.scenes import (
    BUILTIN_INTRINSICS,
    LAB_MOUNT_HEIGHT_M,
    ROOM_CAMERA_HEIGHT_M,
    ROOM_SIZE_XY_M,
    default_data_dir,
    fit_floor_frame,
    look_at,
    project_in_image,
    room_scene,
)


def _person_at(xy: tuple[float, float], heading: float = 0.3) -> np.ndarray:
    bones = sample_bones(np.random.default_rng(0), 1)
    p = PoseParams(np.array([xy]), np.array([heading]), np.zeros(1), np.zeros(1), np.zeros(1))
    return pose_joints(bones, p)[0]


@pytest.mark.parametrize("n", [4, 9, 16])
def test_room_cameras_on_the_walls_see_a_person_in_the_middle(n: int) -> None:
    scene = room_scene(n, default_data_dir())
    assert len(scene.cameras) == n
    X = _person_at((ROOM_SIZE_XY_M[0] / 2, ROOM_SIZE_XY_M[1] / 2))[:N_COCO]
    for cam in scene.cameras.values():
        c = cam.T_world_camera[:3, 3]
        assert c[2] == pytest.approx(ROOM_CAMERA_HEIGHT_M)
        assert 0 < c[0] < ROOM_SIZE_XY_M[0] and 0 < c[1] < ROOM_SIZE_XY_M[1]
        assert min(c[0], ROOM_SIZE_XY_M[0] - c[0], c[1], ROOM_SIZE_XY_M[1] - c[1]) < 0.2  # on a wall
        uv, _, inside = project_in_image(cam.model, X)
        assert inside.all(), cam.camera_id
        np.testing.assert_array_equal(uv, cam.model.project(X))
        assert cam.model.has_distortion


def test_room_lenses_are_the_lab_lenses_or_the_builtin_set(tmp_path) -> None:
    scene = room_scene(4, tmp_path)  # no bonn_lab folder there
    assert all(c.intrinsics == BUILTIN_INTRINSICS for c in scene.cameras.values())
    if LAB.is_dir():
        lab = room_scene(6, default_data_dir())
        widths = {c.intrinsics.width_px for c in lab.cameras.values()}
        assert widths == {848, 640}  # RGB-D and 5 MP lenses at their streamed resolutions
        assert lab.cameras["cam_0"].intrinsics.K[0][0] == pytest.approx(641.553 * 848 / 1280, rel=1e-4)


def test_look_at_aims_the_optical_axis() -> None:
    c, target = np.array([1.0, 2.0, 2.5]), np.array([3.0, 4.0, 1.0])
    T = look_at(c, target)
    z = T[:3, 2]
    np.testing.assert_allclose(z, (target - c) / np.linalg.norm(target - c))
    assert abs(T[2, 0]) < 1e-12  # image x horizontal: no roll
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_fit_floor_frame_recovers_a_tilted_mounting_plane() -> None:
    rng = np.random.default_rng(3)
    # Cameras 2.6 m above a floor in some arbitrary reference frame, all looking down.
    R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    xy = rng.uniform(-8, 8, (12, 2))
    centers_w = np.concatenate([xy, np.full((12, 1), 2.6)], axis=1)
    axes_w = np.tile([0.3, 0.0, -0.9], (12, 1))
    T_ref_world = np.eye(4)
    T_ref_world[:3, :3], T_ref_world[:3, 3] = R, [1.0, -2.0, 0.5]
    centers_ref = centers_w @ R.T + T_ref_world[:3, 3]
    T_world_ref = fit_floor_frame(centers_ref, axes_w @ R.T, 2.6)
    back = centers_ref @ T_world_ref[:3, :3].T + T_world_ref[:3, 3]
    np.testing.assert_allclose(back[:, 2], 2.6, atol=1e-9)


@needs_lab
def test_lab_has_twenty_cameras_hung_about_2_6_m_above_the_fitted_floor() -> None:
    w = World("lab", 3, seed=0)
    assert list(w.cameras) == [f"cam_{i}" for i in range(20)]
    z = np.array([c.T_world_camera[2, 3] for c in w.cameras.values()])
    np.testing.assert_allclose(z, LAB_MOUNT_HEIGHT_M, atol=0.2)
    axes = np.stack([c.T_world_camera[:3, 2] for c in w.cameras.values()])
    assert np.all(axes[:, 2] < -0.2)  # every camera looks down
    res = {c.camera_id: (c.intrinsics.width_px, c.intrinsics.height_px) for c in w.cameras.values()}
    assert res["cam_0"] == (848, 480) and res["cam_4"] == (640, 480)
    # cam_0 stays the reference: the others' poses relative to it are the file's.
    T0 = w.cameras["cam_0"].T_world_camera
    T1 = w.cameras["cam_1"].T_world_camera
    np.testing.assert_allclose((np.linalg.inv(T0) @ T1)[:3, 3],
                               [0.2834353073328207, -0.1222786838223135, -0.2264765244232289], atol=1e-9)


@needs_lab
def test_lab_people_walk_where_several_cameras_see_them() -> None:
    w = World("lab", 4, seed=1)
    for t in np.arange(0.0, 60.0, 3.0):
        X = w.joints_world_m(t)[:, :N_COCO]
        seen = np.stack([project_in_image(c.model, X)[2].all(axis=-1) for c in w.cameras.values()])
        assert np.all(seen.sum(axis=0) >= 3)
