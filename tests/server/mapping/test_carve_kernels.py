"""The parallel carving kernel returns what the serial reference does, and integrate() carves along
one ray per measured voxel."""

from __future__ import annotations

import numpy as np
import pytest

from server.mapping.keys import KeyTable, pack
from server.mapping.raytrace import CARVE_BLOCK_RAYS, carve_rows, carve_rows_serial
from server.mapping.voxels import SemanticVoxelMap


@pytest.mark.parametrize("parallel", [True, False])
def test_parallel_carving_equals_the_serial_reference_rows_and_order(parallel: bool) -> None:
    rng = np.random.default_rng(4)
    table = KeyTable(4096)
    table.insert(np.unique(pack(rng.integers(-20, 20, (3000, 3)))))
    n = 5 * CARVE_BLOCK_RAYS + 17  # several blocks, the last one partial
    origins = rng.uniform(-0.5, 0.5, (n, 3))
    ends = rng.uniform(-2.0, 2.0, (n, 3))
    t_stop = rng.uniform(0.3, 1.0, n)
    stamp_a = np.full(table.row_keys.size, -1, np.int64)
    stamp_a[rng.choice(table.n_rows, 200, replace=False)] = 7  # measured this scan: never freed
    stamp_b = stamp_a.copy()
    a = carve_rows_serial(table.table, table.row_keys, origins, ends, t_stop, 0.1, stamp_a, 7)
    b = carve_rows(table.table, table.row_keys, origins, ends, t_stop, 0.1, stamp_b, 7, parallel=parallel)
    assert a.size > 500
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(stamp_a, stamp_b)
    assert np.unique(b).size == b.size


def test_integration_traces_one_carving_ray_per_measured_voxel() -> None:
    vmap = SemanticVoxelMap()
    # 4 points in each of two voxels of a wall 3 m away
    xyz = np.array([[3.01, y, z] for y in (0.01, 0.04, 0.21, 0.24) for z in (1.01, 1.04)])
    ends, t_stop = vmap.carving_rays(np.zeros(3), xyz)
    assert len(ends) == np.unique(vmap.keys_of(xyz)).size == 2
    np.testing.assert_array_equal(ends, xyz[[0, 4]])  # the first point of each voxel
    assert np.all((t_stop > 0.9) & (t_stop < 1.0))
