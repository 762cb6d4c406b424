"""3D DDA ray traversal (Amanatides & Woo 1987) over a voxel grid, compiled with numba.

A ray from `origin` to `end` visits every voxel its segment passes through, in order, starting
with the origin's voxel; the end voxel (the measurement itself) is never part of the traversal.
Three kernels share the stepping: `traverse` lists visited voxel keys (tests, benchmarks),
`carve_rows` returns each existing map row met by any ray of a scan once (free-space updates;
over blocks of rays, on threads for big batches, then a serial dedupe),
and `count_occupied` counts occupied voxels along camera → joint rays (occlusion).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from server.mapping.keys import AXIS_BITS, AXIS_OFFSET, EMPTY, presence_grid, present, table_find

# A presence grid (keys.presence_grid): meta (PRESENCE_META,) int64 and bits (W,) uint64.
Presence = tuple[NDArray[np.int64], NDArray[np.uint64]]


@numba.njit(cache=True, inline="always")
def _setup(o: NDArray[np.float64], e: NDArray[np.float64], inv_vs: float, i: NDArray[np.int64],
           step: NDArray[np.int64], t_max: NDArray[np.float64], t_delta: NDArray[np.float64]) -> int:
    """Fill the DDA state of one ray; returns the number of voxel steps to the end voxel."""
    n = 0
    for a in range(3):
        p0 = o[a] * inv_vs
        p1 = e[a] * inv_vs
        i0 = np.int64(np.floor(p0))
        i1 = np.int64(np.floor(p1))
        i[a] = i0
        d = p1 - p0
        if i1 > i0:
            step[a] = 1
            t_delta[a] = 1.0 / d
            t_max[a] = (i0 + 1 - p0) / d
        elif i1 < i0:
            step[a] = -1
            t_delta[a] = -1.0 / d
            t_max[a] = (i0 - p0) / d
        else:
            step[a] = 0
            t_delta[a] = np.inf
            t_max[a] = np.inf
        n += abs(i1 - i0)
    return n


@numba.njit(cache=True, inline="always")
def _advance(i: NDArray[np.int64], step: NDArray[np.int64], t_max: NDArray[np.float64],
             t_delta: NDArray[np.float64]) -> float:
    """Step into the next voxel; returns the ray parameter t ∈ [0, 1] at which it is entered."""
    a = 0
    if t_max[1] < t_max[a]:
        a = 1
    if t_max[2] < t_max[a]:
        a = 2
    t = t_max[a]
    i[a] += step[a]
    t_max[a] += t_delta[a]
    return t


@numba.njit(cache=True, inline="always")
def _key(i: NDArray[np.int64]) -> np.int64:
    return (((i[0] + AXIS_OFFSET) << (2 * AXIS_BITS)) | ((i[1] + AXIS_OFFSET) << AXIS_BITS)
            | (i[2] + AXIS_OFFSET))


@numba.njit(cache=True)
def _count_steps(origins: NDArray[np.float64], ends: NDArray[np.float64], inv_vs: float) -> NDArray[np.int64]:
    i = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_max = np.empty(3)
    t_delta = np.empty(3)
    out = np.empty(ends.shape[0], np.int64)
    for r in range(ends.shape[0]):
        out[r] = _setup(origins[r], ends[r], inv_vs, i, step, t_max, t_delta)
    return out


@numba.njit(cache=True, parallel=True)
def _traverse(origins: NDArray[np.float64], ends: NDArray[np.float64], inv_vs: float,
              offsets: NDArray[np.int64], keys: NDArray[np.int64], rays: NDArray[np.int64]) -> None:
    for r in numba.prange(ends.shape[0]):
        i = np.empty(3, np.int64)
        step = np.empty(3, np.int64)
        t_max = np.empty(3)
        t_delta = np.empty(3)
        n = _setup(origins[r], ends[r], inv_vs, i, step, t_max, t_delta)
        k = offsets[r]
        for _ in range(n):
            keys[k] = _key(i)
            rays[k] = r
            k += 1
            _advance(i, step, t_max, t_delta)


def _per_ray(origin_m: NDArray[np.float64], end_m: NDArray[np.float64]) -> NDArray[np.float64]:
    o = np.asarray(origin_m, dtype=np.float64)
    return np.ascontiguousarray(np.broadcast_to(o, end_m.shape) if o.ndim == 1 else o)


def traverse(origin_m: NDArray[np.float64], end_m: NDArray[np.float64],
             voxel_m: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Voxels visited by rays origin_m (3,) or (N, 3) → end_m (N, 3), world metres.

    Returns packed keys (M,) in ray order, each ray from its origin's voxel up to but excluding
    its end voxel, and the ray index (M,) of each.
    """
    end = np.ascontiguousarray(end_m, dtype=np.float64).reshape(-1, 3)
    org = _per_ray(origin_m, end)
    n = _count_steps(org, end, 1.0 / voxel_m)
    offsets = np.concatenate([[0], np.cumsum(n)]).astype(np.int64)
    keys = np.empty(int(offsets[-1]), np.int64)
    rays = np.empty(int(offsets[-1]), np.int64)
    _traverse(org, end, 1.0 / voxel_m, offsets, keys, rays)
    return keys, rays


# Rays per parallel block of carving: enough for the threads to share the work evenly, few enough
# that each block's DDA state is allocated once, not once per ray.
CARVE_BLOCK_RAYS = 1024


@numba.njit(cache=True, inline="always")
def _axis(o: float, e: float, inv_vs: float) -> tuple[np.int64, np.int64, float, float, np.int64]:
    """One axis of _setup as scalars: start index, step, t_max, t_delta, steps along the axis."""
    p0 = o * inv_vs
    p1 = e * inv_vs
    i0 = np.int64(np.floor(p0))
    i1 = np.int64(np.floor(p1))
    d = p1 - p0
    if i1 > i0:
        return i0, np.int64(1), (i0 + 1 - p0) / d, 1.0 / d, i1 - i0
    if i1 < i0:
        return i0, np.int64(-1), (i0 - p0) / d, -1.0 / d, i0 - i1
    return i0, np.int64(0), np.inf, np.inf, np.int64(0)


@numba.njit(cache=True, inline="always")
def _carve_block(b: int, table: NDArray[np.int64], row_keys: NDArray[np.int64], meta: NDArray[np.int64],
                 bits: NDArray[np.uint64], origins: NDArray[np.float64],
                 ends: NDArray[np.float64], t_stop: NDArray[np.float64], inv_vs: float,
                 stamp: NDArray[np.int64], scan_id: np.int64, offsets: NDArray[np.int64],
                 hits: NDArray[np.int32], n_hits: NDArray[np.int64]) -> None:
    """Block b of rays: every existing, not-yet-stamped row each ray enters before its t_stop,
    written from the block's start offset in `hits` (a block's bound is its voxel steps). Only
    reads `stamp`, so blocks never race; duplicates are removed afterwards.

    The same traversal as _setup/_advance (same tie-breaking), with the state in scalars and the
    packed key stepped in place (a ±1 step on an axis adds ±1 at that axis's bit offset), which
    keeps the inner loop in registers. The hash is probed only where the presence grid has a bit."""
    sx = np.int64(1) << (2 * AXIS_BITS)
    sy = np.int64(1) << AXIS_BITS
    r0 = b * CARVE_BLOCK_RAYS
    r1 = min(r0 + CARVE_BLOCK_RAYS, ends.shape[0])
    m = offsets[b]
    last = np.int64(-1)
    for r in range(r0, r1):
        ix, stx, tmx, tdx, nx = _axis(origins[r, 0], ends[r, 0], inv_vs)
        iy, sty, tmy, tdy, ny = _axis(origins[r, 1], ends[r, 1], inv_vs)
        iz, stz, tmz, tdz, nz = _axis(origins[r, 2], ends[r, 2], inv_vs)
        key = (((ix + AXIS_OFFSET) << (2 * AXIS_BITS)) | ((iy + AXIS_OFFSET) << AXIS_BITS)
               | (iz + AXIS_OFFSET))
        dkx, dky, dkz = stx * sx, sty * sy, stz
        stop = t_stop[r]
        t_in = 0.0
        for _ in range(nx + ny + nz):
            if t_in >= stop:
                break
            if present(meta, bits, ix, iy, iz):
                row = table_find(table, row_keys, key)
                # Neighbouring rays of one sensor cross the same voxels one after the other:
                # skipping a repeat of the block's previous hit removes most duplicates early.
                if row != EMPTY and row != last and stamp[row] != scan_id:
                    hits[m] = row
                    m += 1
                    last = row
            if tmy < tmx:
                if tmz < tmy:
                    t_in = tmz
                    tmz += tdz
                    key += dkz
                    iz += stz
                else:
                    t_in = tmy
                    tmy += tdy
                    key += dky
                    iy += sty
            elif tmz < tmx:
                t_in = tmz
                tmz += tdz
                key += dkz
                iz += stz
            else:
                t_in = tmx
                tmx += tdx
                key += dkx
                ix += stx
    n_hits[b] = m - offsets[b]


@numba.njit(cache=True, parallel=True)
def _carve_hits(table: NDArray[np.int64], row_keys: NDArray[np.int64], meta: NDArray[np.int64],
                bits: NDArray[np.uint64], origins: NDArray[np.float64],
                ends: NDArray[np.float64], t_stop: NDArray[np.float64], inv_vs: float,
                stamp: NDArray[np.int64], scan_id: np.int64, offsets: NDArray[np.int64],
                hits: NDArray[np.int32], n_hits: NDArray[np.int64]) -> None:
    """_carve_block over all blocks, in parallel."""
    for b in numba.prange(n_hits.size):
        _carve_block(b, table, row_keys, meta, bits, origins, ends, t_stop, inv_vs, stamp, scan_id, offsets,
                     hits, n_hits)


@numba.njit(cache=True)
def _carve_hits_one(table: NDArray[np.int64], row_keys: NDArray[np.int64], meta: NDArray[np.int64],
                    bits: NDArray[np.uint64], origins: NDArray[np.float64],
                    ends: NDArray[np.float64], t_stop: NDArray[np.float64], inv_vs: float,
                    stamp: NDArray[np.int64], scan_id: np.int64, offsets: NDArray[np.int64],
                    hits: NDArray[np.int32], n_hits: NDArray[np.int64]) -> None:
    """_carve_block over all blocks on this thread."""
    for b in range(n_hits.size):
        _carve_block(b, table, row_keys, meta, bits, origins, ends, t_stop, inv_vs, stamp, scan_id, offsets,
                     hits, n_hits)


@numba.njit(cache=True)
def _dedupe_hits(hits: NDArray[np.int32], offsets: NDArray[np.int64], n_hits: NDArray[np.int64],
                 stamp: NDArray[np.int64], scan_id: np.int64, out: NDArray[np.int64]) -> np.int64:
    """Each hit row once (first seen), stamping it with scan_id; returns how many."""
    m = 0
    for b in range(n_hits.size):
        for k in range(offsets[b], offsets[b] + n_hits[b]):
            row = hits[k]
            if stamp[row] != scan_id:
                stamp[row] = scan_id
                out[m] = row
                m += 1
    return m


@numba.njit(cache=True)
def _block_steps(origins: NDArray[np.float64], ends: NDArray[np.float64], inv_vs: float,
                 n_blocks: int) -> NDArray[np.int64]:
    """Voxel steps of each block of CARVE_BLOCK_RAYS rays (the most hits a block can write)."""
    out = np.zeros(n_blocks, np.int64)
    for b in range(n_blocks):  # a floor per axis and ray: far too little work for a parallel region
        s = 0
        for r in range(b * CARVE_BLOCK_RAYS, min((b + 1) * CARVE_BLOCK_RAYS, ends.shape[0])):
            for a in range(3):
                s += abs(np.int64(np.floor(ends[r, a] * inv_vs)) - np.int64(np.floor(origins[r, a] * inv_vs)))
        out[b] = s
    return out


# Kernels run with or without threads. A parallel region ends in a
# barrier: on a machine shared with other work, a descheduled thread stalls it by a scheduler slice,
# which made the 2-thread kernel slower than one thread on scans of the lab's size (bench map on
# the shared 2-core machine: 0.71 M rays/s on 2 threads vs 0.94 M for the 1.75× slower one-thread
# reference loop). Threads are used only for batches big enough to pay for that.
PARALLEL_MIN_RAYS = 1 << 16


def use_threads(n_rays: int, parallel: bool | None) -> bool:
    """parallel None: threads for ≥ PARALLEL_MIN_RAYS rays when numba has more than one."""
    if parallel is None:
        return n_rays >= PARALLEL_MIN_RAYS and numba.get_num_threads() > 1
    return parallel


def table_presence(table: NDArray[np.int64], row_keys: NDArray[np.int64]) -> Presence:
    """presence_grid of every key a hash table holds (for callers without a cached grid)."""
    return presence_grid(row_keys[table[table != EMPTY]])


def carve_rows(table: NDArray[np.int64], row_keys: NDArray[np.int64], origin_m: NDArray[np.float64],
               end_m: NDArray[np.float64], t_stop: NDArray[np.float64], voxel_m: float,
               stamp: NDArray[np.int64], scan_id: int, presence: Presence | None = None,
               parallel: bool | None = None) -> NDArray[np.int64]:
    """Existing map rows passed through by the rays of one scan, each once, not already stamped
    with `scan_id` (rows stamped before the call — this scan's measured voxels — are never freed).

    end_m (N, 3); t_stop (N,): a ray frees only voxels it enters before t_stop ∈ [0, 1] of its
    length. `stamp` (rows,) is updated in place. Rows come in ray order (first ray to reach each).

    Two passes: traversal and hash lookups in parallel over blocks of rays (the cost), then a
    serial pass that keeps each row once (a few hits per ray: the map stores surfaces, not the free
    space the rays mostly cross). presence: the table's presence grid (KeyTable.presence(), kept
    between scans); built here from the table when not given. parallel: threads or not (None: see
    use_threads); the result is the same.
    """
    meta, bits = presence if presence is not None else table_presence(table, row_keys)
    end = np.ascontiguousarray(end_m, dtype=np.float64).reshape(-1, 3)
    org = _per_ray(origin_m, end)
    inv_vs = 1.0 / voxel_m
    n_blocks = -(-end.shape[0] // CARVE_BLOCK_RAYS)
    steps = _block_steps(org, end, inv_vs, n_blocks)
    offsets = np.zeros(n_blocks, np.int64)
    np.cumsum(steps[:-1], out=offsets[1:])
    # np.empty only maps the pages: a block touches just the few it writes.
    hits = np.empty(int(steps.sum()), np.int32)
    n_hits = np.zeros(n_blocks, np.int64)
    kernel = _carve_hits if use_threads(end.shape[0], parallel) else _carve_hits_one
    kernel(table, row_keys, meta, bits, org, end, np.ascontiguousarray(t_stop, dtype=np.float64), inv_vs,
           stamp, np.int64(scan_id), offsets, hits, n_hits)
    out = np.empty(int(n_hits.sum()), np.int64)
    m = int(_dedupe_hits(hits, offsets, n_hits, stamp, np.int64(scan_id), out))
    return out[:m].copy()


@numba.njit(cache=True)
def _carve_serial(table: NDArray[np.int64], row_keys: NDArray[np.int64], meta: NDArray[np.int64],
                  bits: NDArray[np.uint64], origins: NDArray[np.float64],
                  ends: NDArray[np.float64], t_stop: NDArray[np.float64], inv_vs: float,
                  stamp: NDArray[np.int64], scan_id: np.int64, out: NDArray[np.int64]) -> np.int64:
    i = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_max = np.empty(3)
    t_delta = np.empty(3)
    m = 0
    for r in range(ends.shape[0]):
        n = _setup(origins[r], ends[r], inv_vs, i, step, t_max, t_delta)
        t_in = 0.0
        for _ in range(n):
            if t_in >= t_stop[r]:
                break
            if present(meta, bits, i[0], i[1], i[2]):
                row = table_find(table, row_keys, _key(i))
                if row != EMPTY and stamp[row] != scan_id:
                    stamp[row] = scan_id
                    out[m] = row
                    m += 1
            t_in = _advance(i, step, t_max, t_delta)
    return m


def carve_rows_serial(table: NDArray[np.int64], row_keys: NDArray[np.int64], origin_m: NDArray[np.float64],
                      end_m: NDArray[np.float64], t_stop: NDArray[np.float64], voxel_m: float,
                      stamp: NDArray[np.int64], scan_id: int, presence: Presence | None = None
                      ) -> NDArray[np.int64]:
    """carve_rows on one thread, deduplicating as it goes: the reference the parallel kernel is
    tested and benchmarked against (same rows in the same order)."""
    meta, bits = presence if presence is not None else table_presence(table, row_keys)
    end = np.ascontiguousarray(end_m, dtype=np.float64).reshape(-1, 3)
    org = _per_ray(origin_m, end)
    out = np.empty(stamp.size, np.int64)  # each row is returned at most once
    m = int(_carve_serial(table, row_keys, meta, bits, org, end, np.ascontiguousarray(t_stop, dtype=np.float64),
                          1.0 / voxel_m, stamp, np.int64(scan_id), out))
    return out[:m].copy()


@numba.njit(cache=True)
def _count_occupied(table: NDArray[np.int64], row_keys: NDArray[np.int64], meta: NDArray[np.int64],
                    bits: NDArray[np.uint64], occupied: NDArray[np.bool_], origins: NDArray[np.float64],
                    ends: NDArray[np.float64], inv_vs: float,
                    skip_first: int, stop_at: int) -> NDArray[np.int64]:
    # One thread: a sensor's joints are tens to hundreds of rays, less work than a parallel
    # region's start and barrier (see use_threads).
    out = np.zeros(ends.shape[0], np.int64)
    i = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_max = np.empty(3)
    t_delta = np.empty(3)
    for r in range(ends.shape[0]):
        n = _setup(origins[r], ends[r], inv_vs, i, step, t_max, t_delta)
        c = 0
        for k in range(n):
            if k >= skip_first and present(meta, bits, i[0], i[1], i[2]):
                row = table_find(table, row_keys, _key(i))
                if row != EMPTY and occupied[row]:
                    c += 1
                    if c >= stop_at:
                        break
            _advance(i, step, t_max, t_delta)
        out[r] = c
    return out


def count_occupied(table: NDArray[np.int64], row_keys: NDArray[np.int64], occupied: NDArray[np.bool_],
                   origin_m: NDArray[np.float64], end_m: NDArray[np.float64], voxel_m: float,
                   skip_first: int, stop_at: int, presence: Presence | None = None) -> NDArray[np.int64]:
    """Occupied voxels (capped at `stop_at`) on each ray origin_m → end_m (N, 3), not counting the
    first `skip_first` voxels from the origin nor the end voxel. occupied: (rows,) per map row;
    presence: as for carve_rows."""
    meta, bits = presence if presence is not None else table_presence(table, row_keys)
    end = np.ascontiguousarray(end_m, dtype=np.float64).reshape(-1, 3)
    org = _per_ray(origin_m, end)
    return _count_occupied(table, row_keys, meta, bits, np.ascontiguousarray(occupied), org, end, 1.0 / voxel_m,
                           int(skip_first), int(stop_at))
