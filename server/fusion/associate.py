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
    """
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

    pred_xyz_world: (T, 17, 3) predicted COCO joints (NaN = unknown).
    """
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
