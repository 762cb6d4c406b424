"""Voxel indices ↔ packed int64 keys, and the open-addressing hash table that maps keys to rows.

A voxel (ix, iy, iz) = floor(xyz_world_m / voxel_m) packs into one int64 with 21 bits per axis
(offset 2²⁰), so the map spans ±2²⁰ voxels (±104 km at 10 cm) on each axis.
"""

from __future__ import annotations

from typing import Final

import numba
import numpy as np
from numpy.typing import NDArray

AXIS_BITS: Final = 21
AXIS_OFFSET: Final = 1 << (AXIS_BITS - 1)
AXIS_MASK: Final = (1 << AXIS_BITS) - 1
EMPTY: Final = -1  # table slot holds no row
MAX_LOAD: Final = 0.5  # rehash above this fill (linear probing stays short)


def pack(ijk: NDArray[np.int64]) -> NDArray[np.int64]:
    """Voxel indices (..., 3) -> keys (...,)."""
    v = ijk.astype(np.int64) + AXIS_OFFSET
    return (v[..., 0] << (2 * AXIS_BITS)) | (v[..., 1] << AXIS_BITS) | v[..., 2]


def unpack(keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """Keys (...,) -> voxel indices (..., 3)."""
    k = np.asarray(keys, dtype=np.int64)
    return np.stack([(k >> (2 * AXIS_BITS)) & AXIS_MASK, (k >> AXIS_BITS) & AXIS_MASK, k & AXIS_MASK],
                    axis=-1) - AXIS_OFFSET


def voxel_of(xyz_m: NDArray[np.float64], voxel_m: float) -> NDArray[np.int64]:
    """Voxel indices (..., 3) of points xyz_m (..., 3)."""
    return np.floor(xyz_m / voxel_m).astype(np.int64)


@numba.njit(cache=True, inline="always")
def _hash(key: np.int64, mask: np.int64) -> np.int64:
    # splitmix64 finaliser: spreads neighbouring voxel keys over the table.
    z = np.uint64(key)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return np.int64(z & np.uint64(mask))


@numba.njit(cache=True)
def table_find(table: NDArray[np.int64], row_keys: NDArray[np.int64], key: np.int64) -> np.int64:
    """Row of `key`, or EMPTY."""
    mask = np.int64(table.size - 1)
    h = _hash(key, mask)
    while True:
        r = table[h]
        if r == EMPTY:
            return np.int64(EMPTY)
        if row_keys[r] == key:
            return r
        h = (h + 1) & mask


@numba.njit(cache=True)
def _find_many(table: NDArray[np.int64], row_keys: NDArray[np.int64],
               keys: NDArray[np.int64]) -> NDArray[np.int64]:
    out = np.empty(keys.size, np.int64)
    for i in range(keys.size):
        out[i] = table_find(table, row_keys, keys[i])
    return out


@numba.njit(cache=True)
def _insert_many(table: NDArray[np.int64], row_keys: NDArray[np.int64], n_rows: np.int64,
                 keys: NDArray[np.int64], rows_out: NDArray[np.int64]) -> np.int64:
    """Rows of `keys`, appending absent ones at n_rows…; returns the new row count."""
    mask = np.int64(table.size - 1)
    for i in range(keys.size):
        key = keys[i]
        h = _hash(key, mask)
        while True:
            r = table[h]
            if r == EMPTY:
                table[h] = n_rows
                row_keys[n_rows] = key
                rows_out[i] = n_rows
                n_rows += 1
                break
            if row_keys[r] == key:
                rows_out[i] = r
                break
            h = (h + 1) & mask
    return n_rows


@numba.njit(cache=True)
def _rebuild(row_keys: NDArray[np.int64], n_rows: np.int64, size: np.int64) -> NDArray[np.int64]:
    table = np.full(size, EMPTY, np.int64)
    mask = np.int64(size - 1)
    for r in range(n_rows):
        h = _hash(row_keys[r], mask)
        while table[h] != EMPTY:
            h = (h + 1) & mask
        table[h] = r
    return table


class KeyTable:
    """Sparse key → row index, rows numbered 0… in insertion order (the map's arrays are by row)."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        size = 1 << max(4, int(np.ceil(np.log2(capacity / MAX_LOAD))))
        self.table: NDArray[np.int64] = np.full(size, EMPTY, np.int64)
        self.row_keys: NDArray[np.int64] = np.empty(capacity, np.int64)
        self.n_rows = 0
        self._presence: tuple[NDArray[np.int64], NDArray[np.uint64]] | None = None
        self._presence_rows = 0  # rows the cached presence grid holds

    def find(self, keys: NDArray[np.int64]) -> NDArray[np.int64]:
        """Rows (N,) of keys (N,), EMPTY where absent."""
        return _find_many(self.table, self.row_keys, np.ascontiguousarray(keys, dtype=np.int64))

    def insert(self, keys: NDArray[np.int64]) -> NDArray[np.int64]:
        """Rows (N,) of keys (N,), adding the absent ones."""
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        self.reserve(self.n_rows + keys.size)
        rows = np.empty(keys.size, np.int64)
        self.n_rows = int(_insert_many(self.table, self.row_keys, np.int64(self.n_rows), keys, rows))
        return rows

    def presence(self) -> tuple[NDArray[np.int64], NDArray[np.uint64]]:
        """presence_grid of the table's keys, kept between calls: rows added inside its box only set
        their bits; a row outside it rebuilds the grid."""
        if self._presence is not None and self._presence_rows < self.n_rows:
            meta, bits = self._presence
            ijk = unpack(self.row_keys[self._presence_rows: self.n_rows])
            if np.all((ijk >= meta[:3]) & (ijk < meta[:3] + meta[3:6])):
                _set_bits(meta, bits, ijk)
            else:
                self._presence = None
        if self._presence is None:
            self._presence = presence_grid(self.keys, PRESENCE_MARGIN)
        self._presence_rows = self.n_rows
        return self._presence

    def reserve(self, n_rows: int) -> None:
        if n_rows > self.row_keys.size:
            grown = np.empty(max(n_rows, 2 * self.row_keys.size), np.int64)
            grown[: self.n_rows] = self.row_keys[: self.n_rows]
            self.row_keys = grown
        if n_rows > MAX_LOAD * self.table.size:
            size = self.table.size
            while n_rows > MAX_LOAD * size:
                size *= 2
            self.table = _rebuild(self.row_keys, np.int64(self.n_rows), np.int64(size))

    @property
    def keys(self) -> NDArray[np.int64]:
        return self.row_keys[: self.n_rows]


# A presence grid's bit budget: 2²⁴ bits (2 MB) stays in the last-level cache, where the hash
# table's random reads do not; coarser blocks are used when the keys' bounding box needs more.
PRESENCE_MAX_BITS: Final = 1 << 24
PRESENCE_MARGIN: Final = 16  # voxels: a growing map rebuilds its grid only now and then
# meta layout of a presence grid: low corner (3), extent in voxels (3), blocks along y and z, shift.
PRESENCE_META: Final = 9


def presence_grid(keys: NDArray[np.int64], margin: int = 0) -> tuple[NDArray[np.int64], NDArray[np.uint64]]:
    """Which blocks of 2^shift voxels per axis hold a key: bits over the keys' bounding box, grown
    by `margin` voxels on each side (room for keys added later).

    The ray kernels test a voxel's bit before its hash lookup: rays mostly cross free space, which
    the map does not store, and a bit in a cached array is far cheaper than a probe of a table
    that does not fit in the cache. A set bit only means "look it up"; a clear one, or a voxel
    outside the box, means the key is absent. Returns meta (PRESENCE_META,) int64 — low corner
    (3,), extent in voxels (3,), blocks along y and z, shift — and the bits as uint64 words.
    """
    meta = np.zeros(PRESENCE_META, np.int64)
    if keys.size == 0:
        return meta, np.zeros(1, np.uint64)
    ijk = unpack(keys)
    lo = ijk.min(axis=0) - margin
    ext = ijk.max(axis=0) + margin - lo + 1
    shift = 0
    while np.prod(-(-ext // (1 << shift))) > PRESENCE_MAX_BITS:
        shift += 1
    dims = -(-ext // (1 << shift))
    meta[:3], meta[3:6], meta[6:8], meta[8] = lo, ext, dims[1:], shift
    bits = np.zeros(-(-int(np.prod(dims)) // 64), np.uint64)
    _set_bits(meta, bits, ijk)
    return meta, bits


@numba.njit(cache=True)
def _set_bits(meta: NDArray[np.int64], bits: NDArray[np.uint64], ijk: NDArray[np.int64]) -> None:
    s = meta[8]
    for n in range(ijk.shape[0]):
        b = (((ijk[n, 0] - meta[0]) >> s) * meta[6] + ((ijk[n, 1] - meta[1]) >> s)) * meta[7] \
            + ((ijk[n, 2] - meta[2]) >> s)
        bits[b >> 6] |= np.uint64(1) << np.uint64(b & 63)


@numba.njit(cache=True, inline="always")
def present(meta: NDArray[np.int64], bits: NDArray[np.uint64], ix: np.int64, iy: np.int64,
            iz: np.int64) -> bool:
    """Whether voxel (ix, iy, iz) may hold a key (see presence_grid). Offsets are compared as
    unsigned, so a voxel below the box wraps to a huge value: one test per axis, not two."""
    dx = np.uint64(ix - meta[0])
    dy = np.uint64(iy - meta[1])
    dz = np.uint64(iz - meta[2])
    if dx >= np.uint64(meta[3]) or dy >= np.uint64(meta[4]) or dz >= np.uint64(meta[5]):
        return False
    s = np.uint64(meta[8])
    b = ((dx >> s) * np.uint64(meta[6]) + (dy >> s)) * np.uint64(meta[7]) + (dz >> s)
    return (bits[b >> np.uint64(6)] >> (b & np.uint64(63))) & np.uint64(1) != np.uint64(0)
