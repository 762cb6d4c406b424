"""Snapshots round-trip through SQLite; PLY and floor-map priors; cloud decoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from api.messages import SemanticCloud
from api.semantics import CHAIR, FLOOR, N_CLASSES, WALL
from server.mapping import persist
from server.mapping.ply import read_ply, write_ply
from server.mapping.prior import floor_map_from_image, floor_map_voxels, ply_voxels
from server.mapping.service import MappingService, cloud_points
from server.mapping.voxels import SemanticVoxelMap
from server.store.db import make_engine, make_session_factory
from server.store.migrate import upgrade_to_head


def _map() -> SemanticVoxelMap:
    rng = np.random.default_rng(1)
    vmap = SemanticVoxelMap()
    p = rng.dirichlet(np.ones(N_CLASSES), 500)
    for _ in range(4):
        vmap.integrate(np.array([0.0, 0.0, 2.5]), rng.uniform([-2, -2, 0], [2, 2, 1], (500, 3)), np.log(p))
    vmap.add_prior(vmap.keys_of(np.array([[3.0, 0.0, 1.0]])), np.array([WALL]))
    return vmap


def test_snapshot_round_trip_through_sqlite(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade_to_head(url)
    factory = make_session_factory(make_engine(url))
    vmap = _map()
    sid = persist.save_snapshot(factory, vmap, "test")
    back = persist.load_snapshot(factory, sid)
    assert back is not None and back.n_voxels == vmap.n_voxels
    order = np.argsort(vmap.keys())
    border = np.argsort(back.keys())
    assert np.array_equal(vmap.keys()[order], back.keys()[border])
    for name in ("seen", "occ", "state", "prior", "logp"):
        assert np.array_equal(getattr(vmap, name)[: vmap.n_voxels][order],
                              getattr(back, name)[: back.n_voxels][border]), name
    assert len(persist.to_blob(vmap)) < vmap.n_voxels * (4 * N_CLASSES + 16)  # compressed
    service = MappingService(session_factory=factory)
    service.start()  # loads the newest snapshot
    assert service.map.n_voxels == vmap.n_voxels
    service.stop()


def test_ply_export_reads_back_as_a_prior() -> None:
    xyz = np.array([[0.05, 0.05, 0.02], [1.05, 0.05, 0.02], [1.06, 0.06, 0.03]])
    data = write_ply(xyz, np.zeros((3, 3), np.uint8), np.array([FLOOR, CHAIR, CHAIR]))
    back, label = read_ply(data)
    np.testing.assert_allclose(back, xyz, atol=1e-6)
    assert label is not None and label.tolist() == [FLOOR, CHAIR, CHAIR]
    ascii_ply = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n" \
                b"property float z\nend_header\n1.0 2.0 0.5\n"
    assert read_ply(ascii_ply)[0].tolist() == [[1.0, 2.0, 0.5]]
    keys, classes = ply_voxels(data, SemanticVoxelMap())
    assert len(keys) == 2 and sorted(classes.tolist()) == [FLOOR, CHAIR]


def test_floor_map_extrudes_walls_and_lays_the_floor() -> None:
    img = np.full((20, 30), 254, np.uint8)
    img[0, :] = 0  # a wall along the top row (map y = 0.95 m)
    fm = floor_map_from_image(img, {"resolution": 0.05, "origin": [0.0, 0.0, 0.0]})
    vmap = SemanticVoxelMap()
    keys, classes = floor_map_voxels(fm, vmap, 2.0, None)
    vmap.add_prior(keys, classes)
    wall_rows = vmap.rows_of(np.array([[0.5, 0.97, 0.3], [0.5, 0.97, 1.9]]))
    assert np.all(wall_rows >= 0) and np.all(vmap.class_ids()[wall_rows] == WALL)
    floor_row = vmap.rows_of(np.array([[0.5, 0.4, 0.0]]))[0]
    assert vmap.class_ids()[floor_row] == FLOOR
    assert vmap.rows_of(np.array([[0.5, 0.4, 1.0]]))[0] == -1


def test_cloud_points_spread_the_rest_evenly() -> None:
    cloud = SemanticCloud(frame_index=0, capture_time_s=0.0, xyz_q=[[1000, -500, 3000]],
                          class_ids=[[CHAIR, FLOOR, WALL]], class_prob_q=[[204, 25, 13]])
    xyz, lp = cloud_points(cloud)
    np.testing.assert_allclose(xyz, [[1.0, -0.5, 3.0]])
    p = np.exp(lp[0])
    assert np.isclose(p.sum(), 1.0) and p.argmax() == CHAIR
    rest = np.delete(p, [CHAIR, FLOOR, WALL])
    np.testing.assert_allclose(rest, rest[0])
