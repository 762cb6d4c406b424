"""The edge's semantic cloud: filters, box fusion on the foreground cluster, the wire format."""

from __future__ import annotations

import numpy as np

from api.codec import decode, encode
from api.messages import Encoding
from api.semantics import CHAIR, FLOOR, N_CLASSES
from edge_client.perception.cloud import (
    Detection2D,
    SemanticPoints,
    fuse_boxes,
    ground_plane,
    remove_outliers,
    to_messages,
    voxel_filter,
)

RNG = np.random.default_rng(5)


def test_voxel_filter_keeps_one_point_per_5cm_voxel() -> None:
    xyz = RNG.uniform(0, 0.2, (5000, 3))
    centroid, p, member = voxel_filter(xyz, np.full((5000, N_CLASSES), 1.0 / N_CLASSES))
    assert len(centroid) == 64 and np.allclose(p.sum(axis=1), 1.0)
    assert np.all(np.floor(centroid / 0.05) == np.floor(xyz[member] / 0.05))


def test_outlier_removal_drops_isolated_points() -> None:
    surface = np.column_stack([RNG.uniform(0, 1, (2000, 2)), np.zeros(2000)])
    far = RNG.uniform(3, 6, (20, 3))
    keep = remove_outliers(np.vstack([surface, far]))
    assert keep[-20:].sum() == 0 and keep[:2000].mean() > 0.5


def test_outlier_removal_keeps_a_far_surface_as_well_as_a_near_one() -> None:
    # A floor 2.6 m below the camera (camera frame, +Y down; a lab camera's height) sampled every
    # 0.5° in angle out to 10 m, as a depth image does: its spacing grows with range, yet nothing on
    # it is an outlier (the absolute PCL rule kept none of it beyond 7 m).
    az, el = np.meshgrid(np.radians(np.arange(-20, 20, 0.5)), np.radians(np.arange(16, 70, 0.5)))
    z = 2.6 / np.tan(el)
    floor = np.column_stack([(np.tan(az) * z).ravel(), np.full(z.size, 2.6), z.ravel()])
    stray = np.column_stack([RNG.uniform(-1, 1, 20), RNG.uniform(-1, 0.5, 20), RNG.uniform(2, 8, 20)])
    keep = remove_outliers(np.vstack([floor, stray]))
    r = np.linalg.norm(floor, axis=1)
    near, far = keep[: len(floor)][r < 4], keep[: len(floor)][r > 7]
    assert far.size > 200 and far.mean() > 0.7 and near.mean() > 0.9
    assert keep[len(floor):].sum() == 0


def test_box_fusion_only_touches_the_foreground_cluster_off_the_ground() -> None:
    # camera frame: ground plane at y = 1.5 (camera 1.5 m above it, +Y down), a chair-like blob
    # at 3 m and a wall-like blob at 6 m, both inside the box.
    ground = np.column_stack([RNG.uniform(-1, 1, 3000), np.full(3000, 1.5), RNG.uniform(2, 7, 3000)])
    chair = RNG.normal([0.0, 1.1, 3.0], 0.08, (300, 3))
    wall = RNG.normal([0.0, 0.5, 6.0], 0.1, (300, 3))
    xyz = np.vstack([ground, chair, wall])
    uv = np.zeros((len(xyz), 2)) + 50.0  # every point inside the box
    lp = np.log(np.full((len(xyz), N_CLASSES), 1.0 / N_CLASSES))
    g = ground_plane(xyz, np.random.default_rng(0))
    assert g[:3000].mean() > 0.95 and g[3000:].mean() < 0.05
    out = fuse_boxes(xyz, uv, lp, [Detection2D((0, 0, 100, 100), CHAIR, 0.9)], g)
    is_chair = out.argmax(axis=1) == CHAIR
    assert is_chair[3000:3300].mean() > 0.9
    assert is_chair[:3000].sum() == 0 and is_chair[3300:].sum() == 0
    np.testing.assert_allclose(np.exp(out).sum(axis=1), 1.0)
    assert np.isclose(np.exp(out[3000, CHAIR]), 0.9)


def test_messages_are_bounded_and_round_trip() -> None:
    n = 9000
    p = np.full((n, N_CLASSES), 0.02)
    p[:, FLOOR] = 1.0
    pts = SemanticPoints(RNG.uniform(-5, 5, (n, 3)), np.log(p / p.sum(axis=1, keepdims=True)))
    msgs = to_messages(pts, 3, 12.0)
    assert [len(m.xyz_q) for m in msgs] == [4096, 4096, 808]
    back = decode(encode(msgs[0], Encoding.msgpack))
    np.testing.assert_allclose(np.asarray(back.xyz_q) * back.quantum_m, pts.xyz_cam_m[:4096], atol=6e-4)
    assert all(ids[0] == FLOOR for ids in back.class_ids)
    assert max(sum(q) for q in back.class_prob_q) <= 255
