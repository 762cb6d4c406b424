"""The presence grid only skips lookups that would miss: the kernels find exactly the rows a plain
traversal + hash lookup finds, also when the grid is coarser than a voxel."""

from __future__ import annotations

import numpy as np
import pytest

import server.mapping.keys as keys_mod
from server.mapping.keys import KeyTable, pack, presence_grid, unpack
from server.mapping.raytrace import carve_rows, carve_rows_serial, count_occupied, traverse


def _reference_rows(table: KeyTable, origins: np.ndarray, ends: np.ndarray, t_stop: np.ndarray) -> np.ndarray:
    """Rows of the voxels each ray enters before t_stop, first seen order, by brute force."""
    out: list[int] = []
    seen: set[int] = set()
    for r in range(len(ends)):
        k, _ = traverse(origins[r], ends[r][None], 0.1)
        ijk = unpack(k).astype(np.float64)
        # Entry parameter of each visited voxel: the largest axis crossing reached so far.
        d = (ends[r] - origins[r]) / 0.1
        p0 = origins[r] / 0.1
        with np.errstate(divide="ignore", invalid="ignore"):
            t_axis = np.where(d > 0, (ijk - p0) / d, np.where(d < 0, (ijk + 1 - p0) / d, -np.inf))
        t_in = np.maximum(t_axis.max(axis=1), 0.0)
        t_in[0] = 0.0
        for key, t in zip(k, t_in, strict=True):
            if t >= t_stop[r]:
                break
            row = int(table.find(np.array([key]))[0])
            if row >= 0 and row not in seen:
                seen.add(row)
                out.append(row)
    return np.array(out, np.int64)


@pytest.mark.parametrize("max_bits", [keys_mod.PRESENCE_MAX_BITS, 64])
def test_kernels_with_the_presence_grid_find_what_brute_force_finds(max_bits: int,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(keys_mod, "PRESENCE_MAX_BITS", max_bits)  # 64 bits: blocks of several voxels
    rng = np.random.default_rng(11)
    table = KeyTable(1024)
    # A sparse "surface" map: two walls and scattered voxels, like a room's.
    wall = np.stack(np.meshgrid(np.arange(-15, 15), [12], np.arange(0, 20), indexing="ij"), -1).reshape(-1, 3)
    table.insert(np.unique(pack(np.concatenate([wall, rng.integers(-15, 15, (300, 3))]))))
    presence = presence_grid(table.keys)
    assert max_bits > 64 or presence[0][8] > 0  # the coarse case really is coarse
    n = 800
    origins = rng.uniform(-0.5, 0.5, (n, 3))
    ends = rng.uniform(-1.6, 1.6, (n, 3))
    t_stop = rng.uniform(0.5, 1.0, n)
    expected = _reference_rows(table, origins, ends, t_stop)
    assert expected.size > 80
    for kernel in (carve_rows, carve_rows_serial):
        stamp = np.full(table.row_keys.size, -1, np.int64)
        got = kernel(table.table, table.row_keys, origins, ends, t_stop, 0.1, stamp, 0, presence)
        np.testing.assert_array_equal(got, expected)


def test_key_table_presence_follows_inserts_inside_and_outside_its_box() -> None:
    table = KeyTable(64)
    table.insert(pack(np.array([[0, 0, 0], [3, 3, 3]])))
    table.presence()
    table.insert(pack(np.array([[1, 2, 3], [200, -50, 7]])))  # one inside the padded box, one far out
    meta, bits = table.presence()
    occupied = np.ones(table.n_rows, bool)
    # A ray ending just beyond each key counts it (the end voxel itself is never counted).
    for ijk in ([1, 2, 3], [200, -50, 7], [3, 3, 3]):
        end = (np.array(ijk) + 0.5) * 0.1
        start = end - np.array([0.25, 0.0, 0.0])
        n = count_occupied(table.table, table.row_keys, occupied, start, (end + [0.1, 0, 0])[None], 0.1,
                           0, 5, (meta, bits))
        assert n[0] == 1, ijk
    n = count_occupied(table.table, table.row_keys, occupied, np.array([5.0, 5.0, 5.0]),
                       np.array([[5.0, 5.5, 5.0]]), 0.1, 0, 5, (meta, bits))
    assert n[0] == 0
