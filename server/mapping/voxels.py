"""The sparse semantic voxel map: per voxel an occupancy ring and class log-probabilities.

Parameters from ../shared/docs/reference-parameters.md (Mapping):
- 10 cm voxels;
- occupancy from a ring of the last 16 readings (+1 occupied, −1 free): occupied when the sum
  is > 2, free when it is < −2, otherwise the voxel keeps its state;
- semantics: log class probabilities are added and renormalised with log-sum-exp; the person
  class never enters the map (people are skeletons); a voxel leaving the occupied state loses
  its class (back to uniform); prior-map voxels stay occupied;
- free updates are skipped at grazing angles: a ray frees nothing in its last
  voxel / sin(elevation) metres (capped at 10 voxels), where it skims a horizontal surface
  (floor, table top) and would otherwise carve the very voxels the neighbouring rays measure.

One scan gives each voxel at most one reading, and a measured voxel wins over a traversed one
(OctoMap's rule). Free space is carved along one ray per measured voxel, not per point (OctoMap's
discretised insertion, Hornung et al. 2013): the 5 cm cloud puts several points in each 10 cm
voxel, and their rays from one origin cross the same voxels but for the last one or two — which
the grazing truncation mostly leaves alone anyway — so this traces 2–4× fewer rays for the same
free readings. Free readings only update voxels already in the map: free space is most of the
volume and storing it would cost memory and time for no change of any occupied voxel's fate.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Final

import numba
import numpy as np
from numpy.typing import NDArray

from api.semantics import N_CLASSES, PERSON
from server.mapping.keys import KeyTable, pack, unpack, voxel_of
from server.mapping.raytrace import carve_rows

VOXEL_M: Final = 0.10
RING_READINGS: Final = 16
RING_MASK: Final = (1 << RING_READINGS) - 1
OCCUPIED_ABOVE: Final = 2
FREE_BELOW: Final = -2
GRAZING_MAX_VOXELS: Final = 10
# Class log-probabilities are kept above this (≈ e⁻³⁰): a voxel that has seen 10⁴ chair points
# can still turn into a table within a few dozen observations.
LOG_P_FLOOR: Final = -30.0
PRIOR_CLASS_LOG_P: Final = -12.0  # other classes of a prior voxel: the import is trusted, not certain


class Occupancy(IntEnum):
    unknown = 0
    occupied = 1
    free = 2


@dataclass(frozen=True)
class ScanUpdate:
    """What one scan changed."""

    n_points: int
    n_person_points: int
    occupied_readings: int
    free_readings: int
    became_occupied: int
    became_free: int


def log_normalise(logp: NDArray[np.floating]) -> NDArray[np.floating]:
    """Rows of log-probabilities (..., C) renormalised to sum 1 in probability (log-sum-exp)."""
    m = logp.max(axis=-1, keepdims=True)
    return logp - (m + np.log(np.exp(logp - m).sum(axis=-1, keepdims=True)))


@numba.njit(cache=True)
def _stamp_unique(rows: NDArray[np.int64], stamp: NDArray[np.int64], scan_id: np.int64) -> NDArray[np.int64]:
    """Rows (N,) -> their distinct values in first-seen order, stamping each with scan_id."""
    out = np.empty(rows.size, np.int64)
    m = 0
    for r in rows:
        if stamp[r] != scan_id:
            stamp[r] = scan_id
            out[m] = r
            m += 1
    return out[:m]


@numba.njit(cache=True)
def _accumulate(logp: NDArray[np.float32], rows: NDArray[np.int64], point_logp: NDArray[np.float64]) -> None:
    """logp[rows[i]] += point_logp[i] for every point (repeated rows add up)."""
    for i in range(rows.size):
        r = rows[i]
        for c in range(point_logp.shape[1]):
            logp[r, c] += point_logp[i, c]


class SemanticVoxelMap:
    """Allocentric sparse map, world frame (z up), rows in insertion order (see keys.KeyTable)."""

    def __init__(self, voxel_m: float = VOXEL_M, n_classes: int = N_CLASSES,
                 capacity: int = 1 << 16, origin_m: NDArray[np.float64] | None = None) -> None:
        """origin_m (3,): world position of the grid corner of voxel (0, 0, 0). The default puts the
        floor (z = 0) mid-voxel, so noisy floor returns stay in one voxel layer."""
        self.voxel_m = float(voxel_m)
        self.origin_m = (np.array([0.0, 0.0, -0.5 * voxel_m]) if origin_m is None
                         else np.asarray(origin_m, dtype=np.float64).reshape(3))
        self.n_classes = n_classes
        self.index = KeyTable(capacity)
        cap = self.index.row_keys.size
        self.seen = np.zeros(cap, np.uint16)  # ring: bit 0 newest; 1 = a reading in this slot
        self.occ = np.zeros(cap, np.uint16)  # ring: 1 = that reading was "occupied"
        self.state = np.zeros(cap, np.int8)  # Occupancy
        self.prior = np.zeros(cap, bool)
        self.logp = np.full((cap, n_classes), -np.log(n_classes), np.float32)
        self.stamp = np.full(cap, -1, np.int64)  # scan id of the last scan that measured the row
        self.scans = 0

    # ---- rows -------------------------------------------------------------------------------------
    @property
    def n_voxels(self) -> int:
        return self.index.n_rows

    def _grow(self) -> None:
        cap = self.index.row_keys.size
        old = self.seen.size
        if cap == old:
            return

        def grow(a: NDArray, fill: float | int) -> NDArray:  # type: ignore[type-arg]
            out = np.full((cap, *a.shape[1:]), fill, a.dtype)
            out[:old] = a
            return out

        self.seen, self.occ = grow(self.seen, 0), grow(self.occ, 0)
        self.state, self.prior = grow(self.state, 0), grow(self.prior, False)
        self.logp = grow(self.logp, -np.log(self.n_classes))
        self.stamp = grow(self.stamp, -1)

    def insert(self, keys: NDArray[np.int64]) -> NDArray[np.int64]:
        rows = self.index.insert(keys)
        self._grow()
        return rows

    def rows_of(self, xyz_world_m: NDArray[np.float64]) -> NDArray[np.int64]:
        """Map rows (N,) of the voxels holding points (N, 3); -1 where no voxel exists."""
        return self.index.find(self.keys_of(xyz_world_m))

    def keys_of(self, xyz_world_m: NDArray[np.float64]) -> NDArray[np.int64]:
        """Keys (N,) of the voxels holding world points (N, 3)."""
        xyz = np.asarray(xyz_world_m, np.float64).reshape(-1, 3)
        return pack(voxel_of(xyz - self.origin_m, self.voxel_m))

    def grid_m(self, xyz_world_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """World points (..., 3) in the grid frame the ray kernels use (origin_m at 0)."""
        return np.asarray(xyz_world_m, np.float64) - self.origin_m

    # ---- updates --------------------------------------------------------------------------------
    def integrate(self, origin_world_m: NDArray[np.float64], xyz_world_m: NDArray[np.float64],
                  class_logp: NDArray[np.floating], carve: bool = True) -> ScanUpdate:
        """Fuse one scan: points xyz_world_m (N, 3) measured from sensor origin_world_m (3,), with
        per-point class log-probabilities class_logp (N, C), normalised (each row sums to 1 in
        probability; the map renormalises only per voxel).

        Points whose most likely class is `person` only stop their ray (their voxel is not freed)."""
        xyz = np.asarray(xyz_world_m, dtype=np.float64).reshape(-1, 3)
        lp = np.asarray(class_logp, dtype=np.float64).reshape(-1, self.n_classes)
        scan_id = self.scans
        self.scans += 1
        person = lp.argmax(axis=1) == PERSON
        keys = self.keys_of(xyz)
        rows = self.insert(keys[~person])
        lp = lp[~person]
        occ_rows = _stamp_unique(rows, self.stamp, np.int64(scan_id))
        # Person voxels: stamped (not freed by this scan) if they exist, never created.
        p_rows = self.index.find(keys[person])
        self.stamp[p_rows[p_rows >= 0]] = scan_id
        free_rows = np.zeros(0, np.int64)
        if carve and xyz.shape[0]:
            ends, t_stop = self.carving_rays(origin_world_m, xyz, keys)
            free_rows = carve_rows(self.index.table, self.index.row_keys, self.grid_m(origin_world_m),
                                   self.grid_m(ends), t_stop, self.voxel_m, self.stamp, scan_id,
                                   self.index.presence())
        changed_on, changed_off = self._readings(occ_rows, free_rows)
        self._add_semantics(rows, occ_rows, lp)
        return ScanUpdate(xyz.shape[0], int(person.sum()), occ_rows.size, free_rows.size,
                          changed_on, changed_off)

    def carving_rays(self, origin_world_m: NDArray[np.float64], xyz_world_m: NDArray[np.float64],
                     keys: NDArray[np.int64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The free-space rays of a scan: one per measured voxel, to the first of its points
        (person points included: they stop rays too) -> ray ends (R, 3) world m and t_stop (R,)."""
        xyz = np.asarray(xyz_world_m, dtype=np.float64).reshape(-1, 3)
        _, first = np.unique(self.keys_of(xyz) if keys is None else keys, return_index=True)
        ends = xyz[np.sort(first)]
        return ends, self._t_stop(np.asarray(origin_world_m, np.float64), ends)

    def _t_stop(self, origin: NDArray[np.float64], xyz: NDArray[np.float64]) -> NDArray[np.float64]:
        d = xyz - origin
        length = np.linalg.norm(d, axis=1)
        sin_elev = np.abs(d[:, 2]) / np.maximum(length, 1e-9)
        trunc_m = np.minimum(self.voxel_m / np.maximum(sin_elev, 1e-6), GRAZING_MAX_VOXELS * self.voxel_m)
        return 1.0 - trunc_m / np.maximum(length, 1e-9)

    def _readings(self, occ_rows: NDArray[np.int64], free_rows: NDArray[np.int64]) -> tuple[int, int]:
        rows = np.concatenate([occ_rows, free_rows])
        hit = np.concatenate([np.ones(occ_rows.size, np.uint16), np.zeros(free_rows.size, np.uint16)])
        seen = ((self.seen[rows].astype(np.uint32) << 1) | 1) & RING_MASK
        occ = ((self.occ[rows].astype(np.uint32) << 1) | hit) & RING_MASK
        self.seen[rows], self.occ[rows] = seen, occ
        total = np.bitwise_count(occ).astype(np.int64) - np.bitwise_count(seen & ~occ).astype(np.int64)
        old = self.state[rows]
        new = np.where(total > OCCUPIED_ABOVE, Occupancy.occupied,
                       np.where(total < FREE_BELOW, Occupancy.free, old)).astype(np.int8)
        new[self.prior[rows]] = Occupancy.occupied
        self.state[rows] = new
        was_occ, is_occ = old == Occupancy.occupied, new == Occupancy.occupied
        lost = rows[was_occ & ~is_occ]
        self.logp[lost] = -np.log(self.n_classes)
        return int((~was_occ & is_occ).sum()), int(lost.size)

    def _add_semantics(self, rows: NDArray[np.int64], distinct_rows: NDArray[np.int64],
                       class_logp: NDArray[np.float64]) -> None:
        """Bayes in log space: each voxel adds the log-probabilities of its points (rows (N,),
        class_logp (N, C)), then renormalises (log-sum-exp), floors and drops the person class."""
        if rows.size == 0:
            return
        _accumulate(self.logp, rows, np.ascontiguousarray(class_logp))
        u = distinct_rows
        fused = log_normalise(self.logp[u].astype(np.float64))
        fused[:, PERSON] = -np.inf
        fused = log_normalise(np.maximum(log_normalise(fused), LOG_P_FLOOR))
        self.logp[u] = fused

    def add_prior(self, keys: NDArray[np.int64], class_ids: NDArray[np.int64]) -> None:
        """Voxels of the empty building (keys (N,), classes (N,)): occupied for good, class set."""
        rows = self.insert(keys)
        self.prior[rows] = True
        self.state[rows] = Occupancy.occupied
        lp = np.full((rows.size, self.n_classes), PRIOR_CLASS_LOG_P)
        lp[np.arange(rows.size), class_ids] = 0.0
        self.logp[rows] = log_normalise(lp)

    # ---- views ----------------------------------------------------------------------------------
    def occupied(self) -> NDArray[np.bool_]:
        """(rows,) per row: currently occupied."""
        return self.state[: self.n_voxels] == Occupancy.occupied

    def keys(self) -> NDArray[np.int64]:
        return self.index.keys

    def indices(self) -> NDArray[np.int64]:
        """(rows, 3) voxel indices."""
        return unpack(self.index.keys)

    def centers_m(self, rows: NDArray[np.int64] | None = None) -> NDArray[np.float64]:
        """(rows, 3) voxel centres, world metres."""
        ijk = self.indices() if rows is None else unpack(self.index.keys[rows])
        return (ijk + 0.5) * self.voxel_m + self.origin_m

    def class_ids(self) -> NDArray[np.int64]:
        """(rows,) most likely class per row."""
        return self.logp[: self.n_voxels].argmax(axis=1)

    def class_probability(self) -> NDArray[np.float32]:
        """(rows, C) class probabilities."""
        return np.exp(self.logp[: self.n_voxels])
