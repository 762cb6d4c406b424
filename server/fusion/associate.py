"""Stage 1: cross-view association of 2D person detections into per-person clusters.

Detections are matched by the symmetric epipolar distance between their corresponding joints in
normalised (undistorted) coordinates, averaged over joints valid in both. Existing tracks seed the
clusters first (their predicted skeletons projected into each view); the remaining detections are
added camera by camera (iterative greedy matching, one optimal assignment per camera), so every
cluster holds at most one detection per camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from server.fusion.detections import Detections

# Reference parameters, "Backend: human pose": epipolar association gate 0.05 (normalised).
EPIPOLAR_GATE: Final = 0.05
# Reference parameters: min joint confidence 0.30.
MIN_JOINT_CONF: Final = 0.3
# Fewer common joints than this give no epipolar evidence worth trusting (a single joint pair
# matches by chance along its whole epipolar line).
MIN_COMMON_JOINTS: Final = 3
# A depth reading d ± DEPTH_SIGMAS·σ restricts the epipolar line to a segment (brief: ±3σ).
DEPTH_SIGMAS: Final = 3.0
# Depth σ used when a sensor sends depth but no σ: 5 % of the range (typical stereo/ToF spec).
DEFAULT_DEPTH_SIGMA_REL: Final = 0.05
# Gate on the mean normalised distance between a track's projected prediction and a detection.
# Same scale as the epipolar gate: at 3 m it is 15 cm of mean joint error.
SEED_GATE: Final = 0.05

_BIG: Final = 1e6


@dataclass(frozen=True)
class Association:
    """Clusters of detections, one per hypothesised person.

    members: (C, V) detection row (into Detections) per view, -1 where the view has none.
    track_seed: (C,) index of the predicted track that seeded the cluster, -1 for none.
    """

    members: NDArray[np.int64]
    track_seed: NDArray[np.int64]


def essential_matrices(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """E (V, V, 3, 3) from world→normalised projections P (V, 3, 4): line in b is E[a, b] @ x_a."""
    R, t = P[:, :, :3], P[:, :, 3]
    R_ab = np.einsum("bij,akj->abik", R, R)  # R_b R_aᵀ
    t_ab = t[None, :, :] - np.einsum("abij,aj->abi", R_ab, t)
    tx = np.zeros((*t_ab.shape[:2], 3, 3))
    tx[..., 0, 1], tx[..., 0, 2] = -t_ab[..., 2], t_ab[..., 1]
    tx[..., 1, 0], tx[..., 1, 2] = t_ab[..., 2], -t_ab[..., 0]
    tx[..., 2, 0], tx[..., 2, 1] = -t_ab[..., 1], t_ab[..., 0]
    return tx @ R_ab


def _point_segment_distance(
    p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
) -> NDArray[np.float64]:
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def epipolar_distances(det: Detections, valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Mean symmetric epipolar distance (N, N) between all detections, normalised units.

    valid: (N, 17) joints usable for matching. Entries are inf for detections of the same view or
    with fewer than MIN_COMMON_JOINTS joints valid in both. Where detection m carries depth for a
    joint, its epipolar line in the other view is cut to the segment of depth ± 3σ.

    Without depth (the common case) compiled (`_epipolar_kernel`: the same lines and distances per
    pair as `epipolar_distances_numpy`, which handles depth; a test keeps them equal).
    """
    if det.n == 0 or np.any(det.depth_m > 0):
        return epipolar_distances_numpy(det, valid)
    D = _epipolar_kernel(np.ascontiguousarray(det.xn, dtype=np.float64), det.view.astype(np.int64),
                         np.ascontiguousarray(essential_matrices(det.P)), np.ascontiguousarray(valid))
    return D


def epipolar_distances_numpy(det: Detections, valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """`epipolar_distances` as batched numpy, depth segments included."""
    N = det.n
    if N == 0:
        return np.zeros((0, 0))
    x = np.concatenate([det.xn, np.ones((N, det.xn.shape[1], 1))], axis=-1)  # (N, J, 3)
    # Lines per (view, detection) first — V views ≪ N detections: lines[w, m, a, j] is the line in
    # view w of m's joint j, scaled to unit normal so that |x · line| is a point-line distance.
    E = essential_matrices(det.P)  # (V, V, 3, 3): E[a, b] maps points of a to lines in b
    xT = np.swapaxes(x, 1, 2)  # (N, 3, J)
    lines = np.matmul(np.swapaxes(E[det.view], 0, 1), xT[None])  # (V, M, 3, J)
    norm = np.sqrt(lines[:, :, 0] ** 2 + lines[:, :, 1] ** 2)  # zero only within a view (E = 0)
    lines = lines / np.where(norm > 0, norm, np.inf)[:, :, None]
    L0, L1, L2 = lines[det.view, :, 0], lines[det.view, :, 1], lines[det.view, :, 2]  # (N, M, J)
    d_nm = np.abs(det.xn[:, None, :, 0] * L0 + det.xn[:, None, :, 1] * L1 + L2)  # in n, of m's line

    has_depth = det.depth_m > 0
    if np.any(has_depth):
        d_nm = np.where(has_depth[None, :, :], _segment_distances(det, x, has_depth, d_nm), d_nm)

    vf = valid.astype(np.float64)
    both = vf[:, None, :] * vf[None, :, :]
    count = vf @ vf.T
    D = 0.5 * (np.einsum("nmj,nmj->nm", d_nm, both) + np.einsum("mnj,nmj->nm", d_nm, both))
    D /= np.maximum(count, 1)
    same_view = det.view[:, None] == det.view[None, :]
    D[(count < MIN_COMMON_JOINTS) | same_view | ~np.isfinite(D)] = np.inf
    return D


def _segment_distances(
    det: Detections, x: NDArray[np.float64], has_depth: NDArray[np.bool_], d_line: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Distance in view n of joint j of n to the depth segment of m's joint j -> (N, M, J)."""
    sigma = np.where(det.depth_sigma_m > 0, det.depth_sigma_m, DEFAULT_DEPTH_SIGMA_REL * det.depth_m)
    z = np.stack([np.maximum(det.depth_m - DEPTH_SIGMAS * sigma, 0.05),
                  det.depth_m + DEPTH_SIGMAS * sigma], axis=-1)  # (M, J, 2)
    pts_cam = x[:, :, None, :] * z[..., None]  # (M, J, 2, 3) in m's camera
    R = det.P[:, :, :3]
    t = det.P[:, :, 3]
    Rm, tm = R[det.view], t[det.view]
    pts_w = np.einsum("mki,mjek->mjei", Rm, pts_cam - tm[:, None, None, :])  # R_mᵀ (p − t_m)
    pc = np.einsum("nab,mjeb->nmjea", R[det.view], pts_w) + t[det.view][:, None, None, None, :]
    front = np.all(pc[..., 2] > 0.01, axis=-1)  # (N, M, J)
    with np.errstate(divide="ignore", invalid="ignore"):
        seg = pc[..., :2] / pc[..., 2:3]
    d_seg = _point_segment_distance(det.xn[:, None, :, :], seg[..., 0, :], seg[..., 1, :])
    return np.where(front & has_depth[None], d_seg, d_line)


def seed_costs(
    det: Detections, valid: NDArray[np.bool_], pred_xyz_world: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Mean normalised distance (N, T) between each detection and each track's projected prediction.

    pred_xyz_world: (T, 17, 3) predicted COCO joints (NaN = unknown). Compiled (`_seed_kernel`, the
    same projection and means as `seed_costs_numpy`).
    """
    N, T = det.n, pred_xyz_world.shape[0]
    if N == 0 or T == 0:
        return np.full((N, T), np.inf)
    return _seed_kernel(np.ascontiguousarray(det.xn, dtype=np.float64), det.view.astype(np.int64),
                        np.ascontiguousarray(det.P, dtype=np.float64), np.ascontiguousarray(valid),
                        np.ascontiguousarray(pred_xyz_world, dtype=np.float64), MIN_COMMON_JOINTS)


def seed_costs_numpy(
    det: Detections, valid: NDArray[np.bool_], pred_xyz_world: NDArray[np.float64]
) -> NDArray[np.float64]:
    """`seed_costs` as batched numpy (the compiled kernel's reference)."""
    N, T = det.n, pred_xyz_world.shape[0]
    if N == 0 or T == 0:
        return np.full((N, T), np.inf)
    Xh = np.concatenate([pred_xyz_world, np.ones((*pred_xyz_world.shape[:2], 1))], axis=-1)
    pc = np.einsum("vab,tjb->vtja", det.P, Xh)  # (V, T, J, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.where(pc[..., 2:3] > 0.01, pc[..., :2] / pc[..., 2:3], np.nan)
    d = np.linalg.norm(det.xn[:, None] - proj[det.view], axis=-1)  # (N, T, J)
    ok = valid[:, None, :] & np.isfinite(d)
    count = ok.sum(axis=-1)
    cost = np.where(ok, d, 0.0).sum(axis=-1) / np.maximum(count, 1)
    cost[count < MIN_COMMON_JOINTS] = np.inf
    return cost


def _assign(cost: NDArray[np.float64], gate: float) -> list[tuple[int, int]]:
    if cost.size == 0:
        return []
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, _BIG))
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if cost[r, c] < gate]


def associate(
    det: Detections,
    usable: NDArray[np.bool_],
    pred_xyz_world: NDArray[np.float64] | None = None,
    epipolar_gate: float = EPIPOLAR_GATE,
    seed_gate: float = SEED_GATE,
    min_joint_conf: float = MIN_JOINT_CONF,
    min_views: int = 2,
) -> Association:
    """Cluster detections into persons.

    usable: (N,) detections allowed to take part (e.g. enough valid joints).
    pred_xyz_world: (T, 17, 3) predicted COCO joints of the live tracks, or None.
    Returns the clusters with at least `min_views` views.
    """
    V = len(det.sensor_ids)
    valid = (det.conf >= min_joint_conf) & usable[:, None]
    D = epipolar_distances(det, valid)
    clusters: list[dict[int, int]] = []
    seeds: list[int] = []
    assigned = ~usable.copy()

    if pred_xyz_world is not None and pred_xyz_world.shape[0] > 0 and det.n > 0:
        S = seed_costs(det, valid, pred_xyz_world)
        by_track: dict[int, dict[int, int]] = {}
        for v in range(V):
            rows = np.flatnonzero((det.view == v) & usable)
            for r, t in _assign(S[rows], seed_gate):
                by_track.setdefault(t, {})[v] = int(rows[r])
        for t, mem in sorted(by_track.items()):
            mem = _prune_inconsistent(mem, D, epipolar_gate)
            clusters.append(mem)
            seeds.append(t)
            assigned[list(mem.values())] = True

    for v in range(V):
        rows = np.flatnonzero((det.view == v) & ~assigned)
        if rows.size == 0:
            continue
        if clusters:
            cost = np.full((len(clusters), rows.size), np.inf)
            for c, mem in enumerate(clusters):
                if v in mem:
                    continue
                d = D[list(mem.values())][:, rows]
                fin = np.isfinite(d)
                n_fin = fin.sum(axis=0)
                cost[c] = np.where(n_fin > 0, np.where(fin, d, 0.0).sum(axis=0) / np.maximum(n_fin, 1),
                                   np.inf)
            pairs = _assign(cost, epipolar_gate)
        else:
            pairs = []
        taken = set()
        for c, r in pairs:
            clusters[c][v] = int(rows[r])
            taken.add(r)
        for r in range(rows.size):
            if r not in taken:
                clusters.append({v: int(rows[r])})
                seeds.append(-1)

    keep = [i for i, m in enumerate(clusters) if len(m) >= min_views]
    members = np.full((len(keep), V), -1, dtype=np.int64)
    for k, i in enumerate(keep):
        for v, r in clusters[i].items():
            members[k, v] = r
    return Association(members=members, track_seed=np.array([seeds[i] for i in keep], dtype=np.int64))


def _prune_inconsistent(mem: dict[int, int], D: NDArray[np.float64], gate: float) -> dict[int, int]:
    """Drop seeded members whose mean epipolar distance to the others exceeds the gate (worst first)."""
    mem = dict(mem)
    while len(mem) >= 2:
        views = list(mem)
        rows = np.array([mem[v] for v in views])
        d = D[np.ix_(rows, rows)]
        fin = np.isfinite(d)
        score = np.where(fin, d, 0.0).sum(axis=1) / np.maximum(fin.sum(axis=1), 1)
        score[fin.sum(axis=1) == 0] = 0.0  # no evidence either way: keep
        worst = int(np.argmax(score))
        if score[worst] <= gate:
            break
        del mem[views[worst]]
    return mem


@numba.njit("float64[:, ::1](float64[:, :, ::1], int64[::1], float64[:, :, :, ::1], boolean[:, ::1])", cache=True)
def _epipolar_kernel(
    xn: NDArray[np.float64], view: NDArray[np.int64], E: NDArray[np.float64], valid: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """`epipolar_distances` without depth: xn (N, J, 2), view (N,), E (V, V, 3, 3), valid (N, J)."""
    N, J = xn.shape[0], xn.shape[1]
    V = E.shape[0]
    # lines[w, m, j]: the line in view w of m's joint j, scaled to unit normal (0 within m's view)
    lines = np.empty((V, N, J, 3))
    for m in range(N):
        for w in range(V):
            Em = E[view[m], w]
            for j in range(J):
                x0, x1 = xn[m, j, 0], xn[m, j, 1]
                l0 = Em[0, 0] * x0 + Em[0, 1] * x1 + Em[0, 2]
                l1 = Em[1, 0] * x0 + Em[1, 1] * x1 + Em[1, 2]
                l2 = Em[2, 0] * x0 + Em[2, 1] * x1 + Em[2, 2]
                nrm = np.sqrt(l0 * l0 + l1 * l1)
                if not nrm > 0:
                    nrm = np.inf
                lines[w, m, j, 0], lines[w, m, j, 1], lines[w, m, j, 2] = l0 / nrm, l1 / nrm, l2 / nrm
    d = np.empty((N, N, J))  # d[n, m, j]: n's joint j to m's line in n's view
    for n in range(N):
        for m in range(N):
            for j in range(J):
                L = lines[view[n], m, j]
                d[n, m, j] = abs(xn[n, j, 0] * L[0] + xn[n, j, 1] * L[1] + L[2])
    D = np.empty((N, N))
    for n in range(N):
        for m in range(N):
            s_nm, s_mn, count = 0.0, 0.0, 0
            for j in range(J):
                b = 1.0 if valid[n, j] and valid[m, j] else 0.0
                s_nm += d[n, m, j] * b
                s_mn += d[m, n, j] * b
                count += valid[n, j] and valid[m, j]
            v = 0.5 * (s_nm + s_mn) / max(count, 1)
            D[n, m] = np.inf if count < MIN_COMMON_JOINTS or view[n] == view[m] or not np.isfinite(v) else v
    return D


@numba.njit("float64[:, ::1](float64[:, :, ::1], int64[::1], float64[:, :, ::1], boolean[:, ::1], "
            "float64[:, :, ::1], int64)", cache=True)
def _seed_kernel(
    xn: NDArray[np.float64], view: NDArray[np.int64], P: NDArray[np.float64], valid: NDArray[np.bool_],
    pred: NDArray[np.float64], min_common: int,
) -> NDArray[np.float64]:
    """`seed_costs`: xn (N, J, 2), view (N,), P (V, 3, 4), valid (N, J), pred (T, J, 3)."""
    N, J = xn.shape[0], xn.shape[1]
    V, T = P.shape[0], pred.shape[0]
    proj = np.empty((V, T, J, 2))
    for v in range(V):
        for t in range(T):
            for j in range(J):
                X0, X1, X2 = pred[t, j, 0], pred[t, j, 1], pred[t, j, 2]
                pc0 = P[v, 0, 0] * X0 + P[v, 0, 1] * X1 + P[v, 0, 2] * X2 + P[v, 0, 3]
                pc1 = P[v, 1, 0] * X0 + P[v, 1, 1] * X1 + P[v, 1, 2] * X2 + P[v, 1, 3]
                pc2 = P[v, 2, 0] * X0 + P[v, 2, 1] * X1 + P[v, 2, 2] * X2 + P[v, 2, 3]
                if pc2 > 0.01:
                    proj[v, t, j, 0], proj[v, t, j, 1] = pc0 / pc2, pc1 / pc2
                else:
                    proj[v, t, j, 0] = proj[v, t, j, 1] = np.nan
    cost = np.empty((N, T))
    for n in range(N):
        for t in range(T):
            s, count = 0.0, 0
            for j in range(J):
                du = xn[n, j, 0] - proj[view[n], t, j, 0]
                dv = xn[n, j, 1] - proj[view[n], t, j, 1]
                dist = np.sqrt(du * du + dv * dv)
                if valid[n, j] and np.isfinite(dist):
                    s += dist
                    count += 1
            cost[n, t] = np.inf if count < min_common else s / max(count, 1)
    return cost
