"""Joint uncertainty spheres: radius 2σ, one batched node, drawn only while the layer is shown."""

from __future__ import annotations

import numpy as np

from server.dashboard import Dashboard
from server.dashboard.palette import track_rgb
from server.dashboard.synthetic import person_at, ring_cameras, walking_scene
from server.dashboard.uncertainty_layer import (
    ICOSAHEDRON_FACES,
    ICOSAHEDRON_VERTICES,
    MIN_RADIUS_M,
    SIGMA_SCALE,
    joint_spheres,
)


def test_icosahedron_is_a_closed_unit_sphere_mesh() -> None:
    np.testing.assert_allclose(np.linalg.norm(ICOSAHEDRON_VERTICES, axis=1), 1.0, rtol=1e-6)
    edges = np.sort(np.concatenate([ICOSAHEDRON_FACES[:, [0, 1]], ICOSAHEDRON_FACES[:, [1, 2]],
                                    ICOSAHEDRON_FACES[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert len(counts) == 30 and np.all(counts == 2)  # every edge shared by exactly two faces


def test_spheres_follow_sigma_and_skip_unknown_joints() -> None:
    p = person_at(3, 1.0, 2.0)
    p.joints_xyz_m[0] = None
    p.joint_sigma_m = [0.05] * 10 + [None] * 9
    centres, radii, rgb = joint_spheres([p])
    assert len(centres) == 18  # 19 joints, the nose unknown
    np.testing.assert_allclose(centres[0], p.joints_xyz_m[1], atol=1e-6)
    np.testing.assert_allclose(radii[:9], SIGMA_SCALE * 0.05, rtol=1e-6)
    np.testing.assert_allclose(radii[9:], MIN_RADIUS_M)
    assert np.all(rgb == track_rgb(3))


def test_no_persons_no_spheres() -> None:
    centres, radii, rgb = joint_spheres([])
    assert centres.shape == (0, 3) and radii.shape == (0,) and rgb.shape == (0, 3)


def test_layer_draws_only_when_shown(dashboard: Dashboard) -> None:
    cameras = ring_cameras(2)
    dashboard.update(cameras, walking_scene(1, 0.0), {})
    assert dashboard.uncertainty.handle is None  # hidden by default: nothing computed or sent
    dashboard.panel.show_layer("uncertainty", True)
    dashboard.update(cameras, walking_scene(2, 0.1), {})
    handle = dashboard.uncertainty.handle
    assert handle is not None and len(handle.batched_positions) == 2 * 19
    dashboard.update(cameras, walking_scene(3, 0.2), {})
    assert dashboard.uncertainty.handle is handle  # same count: updated in place
    dashboard.update(cameras, walking_scene(4, 0.3, track_ids=(1,)), {})
    smaller = dashboard.uncertainty.handle
    assert smaller is not None and len(smaller.batched_positions) == 19
    dashboard.update(cameras, walking_scene(5, 0.4, track_ids=()), {})
    assert dashboard.uncertainty.handle is None
