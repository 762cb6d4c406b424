"""Pure geometry and bookkeeping of the 3D view, without a viser server."""

from __future__ import annotations

import numpy as np
import pytest

from api.camera import Intrinsics
from api.joints import N_BODY, NECK, PELVIS, B
from server.dashboard.geometry import (
    LABEL_LIFT_M,
    SKELETON_EDGES,
    frustum_fov_aspect,
    joints_array,
    label_position,
    polyline_segments,
    pose_wxyz_position,
    skeleton_segments,
    trail_anchor,
)
from server.dashboard.palette import TRACK_PALETTE, status_rgb, track_rgb
from server.dashboard.synthetic import STANDING_BODY_M, look_at_T_world_camera, ring_cameras
from server.dashboard.trails import TrailHistory


def test_standing_body_has_every_body_joint() -> None:
    assert STANDING_BODY_M.shape == (N_BODY, 3)


def test_skeleton_edges_are_coco_plus_neck_and_pelvis_bones() -> None:
    edges = {tuple(e) for e in SKELETON_EDGES.tolist()}
    assert len(edges) == len(SKELETON_EDGES) == 16 + 6
    assert (PELVIS, NECK) in edges and (NECK, B["nose"]) in edges
    assert (B["l_shoulder"], B["l_elbow"]) in edges


def test_frustum_fov_is_vertical_and_aspect_is_width_over_height() -> None:
    intr = Intrinsics(K=[[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]], width_px=640, height_px=480)
    fov, aspect = frustum_fov_aspect(intr)
    assert fov == pytest.approx(2 * np.arctan(240 / 400))
    assert aspect == pytest.approx(640 / 480)


def test_pose_quaternion_round_trips_the_rotation() -> None:
    T = look_at_T_world_camera(np.array([3.0, -2.0, 2.5]), np.array([0.0, 0.0, 1.0]))
    wxyz, position = pose_wxyz_position(T)
    w, x, y, z = wxyz
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_array_equal(position, [3.0, -2.0, 2.5])


def test_ring_cameras_look_at_the_room_centre_with_opencv_axes() -> None:
    for camera in ring_cameras(4).values():
        uv = camera.project(np.array([0.0, 0.0, 1.0]))
        np.testing.assert_allclose(uv, [640.0, 360.0], atol=1e-9)
        # +Y of an upright OpenCV camera points down in the world.
        assert (camera.T_world_camera[:3, :3] @ [0, 1, 0])[2] < 0


def test_joints_array_marks_null_and_malformed_rows_unknown() -> None:
    rows: list[list[float] | None] = [[float(i), 0.0, 1.0] for i in range(N_BODY)]
    rows[3] = None
    rows[4] = [1.0, 2.0]
    xyz = joints_array(rows)
    assert xyz.shape == (N_BODY, 3)
    assert np.isnan(xyz[3]).all() and np.isnan(xyz[4]).all()
    np.testing.assert_array_equal(xyz[5], [5.0, 0.0, 1.0])
    assert np.isnan(joints_array(rows[:10])[10:]).all()


def test_skeleton_segments_skip_bones_with_an_unknown_end() -> None:
    xyz = STANDING_BODY_M.copy()
    assert skeleton_segments(xyz).shape == (len(SKELETON_EDGES), 2, 3)
    xyz[B["l_wrist"]] = np.nan  # only the l_elbow–l_wrist bone uses it
    segments = skeleton_segments(xyz)
    assert segments.shape == (len(SKELETON_EDGES) - 1, 2, 3)
    assert np.isfinite(segments).all()
    assert skeleton_segments(np.full((N_BODY, 3), np.nan)).shape == (0, 2, 3)


def test_label_sits_above_the_head_and_falls_back_when_the_head_is_unknown() -> None:
    xyz = STANDING_BODY_M.copy()
    pos = label_position(xyz)
    assert pos is not None
    np.testing.assert_allclose(pos[:2], xyz[B["nose"], :2])
    assert pos[2] == pytest.approx(xyz[:, 2].max() + LABEL_LIFT_M)
    xyz[B["nose"]] = np.nan
    pos = label_position(xyz)
    assert pos is not None
    np.testing.assert_allclose(pos[:2], xyz[NECK, :2])
    assert label_position(np.full((N_BODY, 3), np.nan)) is None


def test_trail_anchor_prefers_pelvis_then_hips() -> None:
    xyz = STANDING_BODY_M.copy()
    np.testing.assert_array_equal(trail_anchor(xyz), xyz[PELVIS])
    xyz[PELVIS] = np.nan
    xyz[B["l_hip"]] = np.nan
    np.testing.assert_array_equal(trail_anchor(xyz), xyz[B["r_hip"]])
    xyz[B["r_hip"]] = np.nan
    assert trail_anchor(xyz) is None


def test_polyline_segments_chain_consecutive_points() -> None:
    p = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    segments = polyline_segments(p)
    np.testing.assert_array_equal(segments, [[[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [1, 1, 0]]])
    assert polyline_segments(p[:1]).shape == (0, 2, 3)


def test_trail_history_keeps_a_sliding_window_and_survives_a_clock_jump_back() -> None:
    trails = TrailHistory(window_s=2.0)
    for k in range(25):
        t = 0.125 * k  # exact in binary, so the window edges are exact too
        trails.add(7, t, np.array([t, 0.0, 0.0]))
        trails.advance(t)
    pts = trails.points(7)
    assert pts[0, 0] == pytest.approx(1.0) and pts[-1, 0] == pytest.approx(3.0)
    assert len(pts) == 17
    trails.advance(0.5)  # a replay restarted: everything recorded is now in the future
    assert trails.track_ids() == set()
    assert trails.points(7).shape == (0, 3)


def test_track_colours_are_stable_and_statuses_are_checked() -> None:
    assert track_rgb(3) == track_rgb(3 + len(TRACK_PALETTE)) == TRACK_PALETTE[3]
    assert track_rgb(1) != track_rgb(2)
    assert status_rgb("live") != status_rgb("stale") != status_rgb("error") != status_rgb("offline")
    with pytest.raises(ValueError, match="'dead'"):
        status_rgb("dead")


def test_initial_view_frames_every_camera() -> None:
    from server.dashboard.geometry import VIEWER_FOV_RAD, initial_view

    centres = np.array([[0.15, 0.15, 2.5], [5.85, 7.85, 2.5], [5.85, 0.15, 2.5], [0.15, 7.85, 2.5]])
    eye, look_at = initial_view(centres)
    np.testing.assert_allclose(look_at, (3.0, 4.0, 1.0))
    forward = np.subtract(look_at, eye) / np.linalg.norm(np.subtract(look_at, eye))
    rays = centres - eye
    angles = np.arccos(rays @ forward / np.linalg.norm(rays, axis=1))
    assert np.all(angles < VIEWER_FOV_RAD / 2)  # inside the vertical half-angle, hence on screen
    assert eye[2] > look_at[2]
