"""Log-space semantics, the occupancy ring, carving of a moved box, DDA exactness, occlusion."""

from __future__ import annotations

import numpy as np
import pytest

from api.semantics import CHAIR, N_CLASSES, PERSON, TABLE
from server.mapping.keys import KeyTable, pack, unpack
from server.mapping.occlusion import occluded
from server.mapping.raytrace import traverse
from server.mapping.voxels import LOG_P_FLOOR, Occupancy, SemanticVoxelMap

RNG = np.random.default_rng(3)


def _logp(p: np.ndarray) -> np.ndarray:
    return np.log(p / p.sum(axis=-1, keepdims=True))


def test_key_table_finds_what_it_inserted_across_growth() -> None:
    t = KeyTable(16)
    ijk = RNG.integers(-1000, 1000, (5000, 3))
    keys = pack(ijk)
    rows = t.insert(keys)
    assert np.array_equal(unpack(t.keys), ijk[np.sort(np.unique(rows, return_index=True)[1])])
    assert np.array_equal(t.find(keys), rows)
    assert np.all(t.find(pack(ijk + 5000)) == -1)


def test_log_space_fusion_equals_the_normalised_product() -> None:
    vmap = SemanticVoxelMap()
    p = RNG.dirichlet(np.ones(N_CLASSES), 6)
    p[:, PERSON] = 1e-3
    for k in range(6):
        vmap.integrate(np.array([0.0, 0.0, 2.0]), np.array([[0.55, 0.55, 0.55]]), _logp(p[k])[None],
                       carve=False)
    q = np.prod(p, axis=0) / N_CLASSES
    q[PERSON] = 0.0
    q /= q.sum()
    got = vmap.class_probability()[0]
    assert got[PERSON] < 1e-10
    np.testing.assert_allclose(got, q, rtol=1e-4, atol=1e-7)


def test_ten_thousand_updates_do_not_underflow_and_can_still_change_class() -> None:
    vmap = SemanticVoxelMap()
    chair = np.full(N_CLASSES, 0.02)
    chair[CHAIR] = 1.0
    xyz = np.full((10_000, 3), 0.55)
    vmap.integrate(np.zeros(3), xyz, np.tile(_logp(chair), (10_000, 1)), carve=False)
    lp = vmap.logp[0]
    assert np.all(np.isfinite(lp)) and lp.min() >= LOG_P_FLOOR - 1
    assert vmap.class_ids()[0] == CHAIR and np.isclose(vmap.class_probability()[0].sum(), 1.0, atol=1e-5)
    table = np.full(N_CLASSES, 0.02)
    table[TABLE] = 1.0
    for _ in range(20):
        vmap.integrate(np.zeros(3), xyz[:1], _logp(table)[None], carve=False)
    assert vmap.class_ids()[0] == TABLE


def test_person_points_never_enter_the_map() -> None:
    vmap = SemanticVoxelMap()
    person = np.full(N_CLASSES, 0.01)
    person[PERSON] = 1.0
    vmap.integrate(np.zeros(3), np.array([[1.05, 1.05, 1.05]]), _logp(person)[None])
    assert vmap.n_voxels == 0


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_dda_visits_exactly_the_voxels_of_an_axis_aligned_ray(axis: int) -> None:
    o = np.array([0.05, 0.05, 0.05])
    e = o.copy()
    e[axis] += 0.7
    keys, rays = traverse(o, e[None], 0.1)
    want = np.zeros((7, 3), np.int64)
    want[:, axis] = np.arange(7)
    assert np.array_equal(unpack(keys), want) and np.all(rays == 0)


def test_dda_visits_exactly_the_voxels_of_diagonal_rays() -> None:
    o = RNG.uniform(-1, 1, (50, 3))
    e = o + RNG.uniform(-2, 2, (50, 3))
    keys, rays = traverse(o, e, 0.1)
    s = np.linspace(0, 1, 200_001)[:, None]
    for r in range(50):
        dense = np.floor((o[r] + s * (e[r] - o[r])) / 0.1).astype(np.int64)
        want = np.unique(dense, axis=0)
        end = np.floor(e[r] / 0.1).astype(np.int64)
        want = want[np.any(want != end, axis=1)]
        got = unpack(keys[rays == r])
        assert len(got) == len(np.unique(got, axis=0))
        assert np.array_equal(np.unique(got, axis=0), want), r
        # consecutive voxels are face neighbours (a 6-connected walk)
        path = np.vstack([got, end])
        assert np.all(np.abs(np.diff(path, axis=0)).sum(axis=1) == 1)


def _box_surface(lo: np.ndarray, hi: np.ndarray, step: float = 0.03) -> np.ndarray:
    g = [np.linspace(lo[a], hi[a], int(np.ceil((hi[a] - lo[a]) / step)) + 1) for a in range(3)]
    X, Y, Z = np.meshgrid(*g, indexing="ij")
    pts = np.stack([X, Y, Z], -1).reshape(-1, 3)
    on = np.any(np.isclose(pts, lo, atol=step / 2) | np.isclose(pts, hi, atol=step / 2), axis=1)
    return pts[on]


def _floor(xmax: float = 4.0) -> np.ndarray:
    g = np.arange(0.01, xmax, 0.03)
    X, Y = np.meshgrid(g, g, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], -1)


def test_carving_removes_a_moved_box() -> None:
    vmap = SemanticVoxelMap()
    cam = np.array([2.0, 2.0, 2.6])
    lo, hi = np.array([1.0, 1.0, 0.0]), np.array([1.5, 1.5, 0.8])
    chair = np.full(N_CLASSES, 0.02)
    chair[CHAIR] = 1.0

    def scan(box_lo: np.ndarray, box_hi: np.ndarray) -> None:
        floor = _floor()
        inside = np.all((floor[:, :2] >= box_lo[:2]) & (floor[:, :2] <= box_hi[:2]), axis=1)
        pts = np.vstack([floor[~inside], _box_surface(box_lo, box_hi)])
        # keep what the camera sees: points whose ray does not pass through the box first
        vmap.integrate(cam, pts, np.tile(_logp(chair), (len(pts), 1)))

    for _ in range(5):
        scan(lo, hi)
    top = np.array([[1.25, 1.25, 0.75]])
    assert vmap.state[vmap.rows_of(top)[0]] == Occupancy.occupied
    assert vmap.class_ids()[vmap.rows_of(top)[0]] == CHAIR
    moved = np.array([2.5, 2.5, 0.0])
    for _ in range(12):
        scan(lo + moved, hi + moved)
    row = vmap.rows_of(top)[0]
    assert vmap.state[row] == Occupancy.free
    assert np.isclose(vmap.class_probability()[row].max(), 1.0 / N_CLASSES)
    assert vmap.state[vmap.rows_of(np.array([[3.75, 3.75, 0.75]]))[0]] == Occupancy.occupied


def test_prior_voxels_stay_occupied() -> None:
    vmap = SemanticVoxelMap()
    wall = vmap.keys_of(np.array([[1.05, 0.05, 1.05]]))
    vmap.add_prior(wall, np.array([1]))
    far = np.array([[1.05, -3.0, 1.05]])
    for _ in range(20):
        vmap.integrate(np.array([1.05, 3.0, 1.05]), far, _logp(np.ones(N_CLASSES))[None])
    assert vmap.state[vmap.index.find(wall)[0]] == Occupancy.occupied


def test_occlusion_behind_a_wall_and_not_in_the_open() -> None:
    vmap = SemanticVoxelMap()
    y = np.arange(-2.0, 2.0, 0.05)
    z = np.arange(0.0, 2.5, 0.05)
    Y, Z = np.meshgrid(y, z)
    # a 20 cm wall (two voxels thick) at x = 3.0–3.2 m
    wall = np.concatenate([np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], -1) for x in (3.02, 3.12)])
    keys = np.unique(vmap.keys_of(wall))
    vmap.add_prior(keys, np.ones(keys.size, np.int64))
    cam = np.array([0.0, 0.0, 2.0])
    joints = np.array([[[5.0, 0.0, 1.2], [2.0, 0.0, 1.2], [5.0, 4.0, 1.2]]])
    occ = occluded(vmap, cam, joints)
    assert occ.tolist() == [[True, False, False]]
    assert occluded(vmap, cam, np.full((1, 2, 3), np.nan)).tolist() == [[False, False]]
