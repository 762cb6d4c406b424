"""The sensor's semantic point cloud: depth → points → 5 cm voxel filter → statistical outlier
removal → per-point class probabilities (segmentation softmax × detection boxes, Bayes in log
space) → compact SemanticCloud messages (api/messages.py, 12 B per point).

Reference parameters (Edge sensor, semantic cloud): 1 Hz; 5 cm voxel filter; outlier filter k = 10,
0.5 σ (on spacing relative to range, see remove_outliers); depth 0.3–12 m. Box fusion follows the
mission (§1): the detected class gets the detector's score and the rest is spread evenly (maximum
entropy), applied only to the foreground Euclidean cluster inside the box once the ground plane is
removed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from api.messages import MAX_CLOUD_POINTS, SemanticCloud
from api.semantics import N_CLASSES, TOP_K_CLASSES
from edge_client.sources.base import SourceFrame

VOXEL_FILTER_M: Final = 0.05
OUTLIER_K: Final = 10
OUTLIER_STD_RATIO: Final = 0.5
MIN_DEPTH_M: Final = 0.3
MAX_DEPTH_M: Final = 12.0
CLOUD_RATE_HZ: Final = 1.0
GROUND_TOLERANCE_M: Final = 0.04  # RANSAC inlier band of the ground plane
GROUND_ITERATIONS: Final = 64
CLUSTER_TOLERANCE_M: Final = 0.12  # Euclidean clustering: neighbours closer than this join a cluster
MIN_CLUSTER_SHARE: Final = 0.1  # the foreground cluster needs this share of the box's points
QUANTUM_M: Final = 0.001


@dataclass(frozen=True)
class Detection2D:
    """A detection box (x0, y0, x1, y1) in pixels of the depth grid's image, its class and score."""

    box_px: tuple[float, float, float, float]
    class_id: int
    score: float


def depth_to_points(depth_m: NDArray[np.floating], rays_z1: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Camera-frame points (N, 3) of valid depth pixels (H, W) and their flat pixel index (N,).
    rays_z1 (H, W, 3): per pixel the camera ray scaled to z = 1."""
    d = depth_m.reshape(-1).astype(np.float64)
    idx = np.flatnonzero((d >= MIN_DEPTH_M) & (d <= MAX_DEPTH_M))
    return rays_z1.reshape(-1, 3)[idx] * d[idx, None], idx


def voxel_filter(xyz_m: NDArray[np.float64], prob: NDArray[np.float64], voxel_m: float = VOXEL_FILTER_M
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """One point per occupied voxel: the centroid (M, 3), the mean class probabilities (M, C) and
    the index of one member (M,) (to find its pixel)."""
    ijk = np.floor(xyz_m / voxel_m).astype(np.int64)
    _, first, inv, counts = np.unique(ijk, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    centroid = np.zeros((first.size, 3))
    np.add.at(centroid, inv, xyz_m)
    mean_p = np.zeros((first.size, prob.shape[1]))
    np.add.at(mean_p, inv, prob)
    return centroid / counts[:, None], mean_p / counts[:, None], first


def remove_outliers(xyz_m: NDArray[np.float64], k: int = OUTLIER_K,
                    std_ratio: float = OUTLIER_STD_RATIO) -> NDArray[np.bool_]:
    """Statistical outlier removal (PCL's) on range-relative spacing: keep camera-frame points
    (N, 3) whose mean distance to their k nearest neighbours, divided by their range, is at most
    mean + std_ratio · std over the cloud -> keep mask (N,).

    Divided by range because a depth image's points lie one pixel apart in angle, so their spacing
    grows with range: PCL's absolute rule kept 5 % of the lab's points beyond 8 m (cam_2, one
    frame; 97 % at 4–6 m) — the far floor and walls the map needs to carve a moved chair — and
    kept them all once divided (71 % beyond 8 m, 70 % at 4–6 m)."""
    if xyz_m.shape[0] <= k:
        return np.ones(xyz_m.shape[0], bool)
    dist, _ = cKDTree(xyz_m).query(xyz_m, k + 1)
    rel = dist[:, 1:].mean(axis=1) / np.maximum(np.linalg.norm(xyz_m, axis=1), MIN_DEPTH_M)
    return rel <= rel.mean() + std_ratio * rel.std()


def ground_plane(xyz_m: NDArray[np.float64], rng: np.random.Generator,
                 tolerance_m: float = GROUND_TOLERANCE_M) -> NDArray[np.bool_]:
    """Inliers (N,) of the dominant plane (RANSAC, all hypotheses scored at once): the ground."""
    n = xyz_m.shape[0]
    if n < 3:
        return np.zeros(n, bool)
    sample = xyz_m[rng.integers(0, n, (GROUND_ITERATIONS, 3))]  # (I, 3, 3)
    normal = np.cross(sample[:, 1] - sample[:, 0], sample[:, 2] - sample[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    good = norm > 1e-9
    normal = normal[good] / norm[good, None]
    offset = np.einsum("ij,ij->i", normal, sample[good, 0])
    sub = xyz_m[rng.integers(0, n, min(n, 2000))]
    score = (np.abs(sub @ normal.T - offset) < tolerance_m).sum(axis=0)
    best = int(np.argmax(score))
    return np.abs(xyz_m @ normal[best] - offset[best]) < tolerance_m


def foreground_cluster(xyz_m: NDArray[np.float64], tolerance_m: float = CLUSTER_TOLERANCE_M) -> NDArray[np.bool_]:
    """The nearest sizeable Euclidean cluster of camera-frame points (N, 3) -> member mask (N,)."""
    n = xyz_m.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    pairs = cKDTree(xyz_m).query_pairs(tolerance_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    counts = np.bincount(label)
    sizeable = np.flatnonzero(counts >= max(1, MIN_CLUSTER_SHARE * n))
    depth = np.array([np.median(xyz_m[label == c, 2]) for c in sizeable])  # few clusters per box
    return label == sizeable[int(np.argmin(depth))]


def detection_log_prob(class_id: int, score: float) -> NDArray[np.float64]:
    """(C,) log-probabilities of one detection: its class has `score`, the rest is spread evenly."""
    p = np.full(N_CLASSES, (1.0 - score) / (N_CLASSES - 1))
    p[class_id] = score
    return np.log(np.maximum(p, 1e-6))


def fuse_boxes(xyz_m: NDArray[np.float64], pixel_uv: NDArray[np.float64], log_p: NDArray[np.float64],
               detections: list[Detection2D], ground: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Bayesian product (log space, renormalised) of point class log-probabilities (N, C) with each
    detection, restricted to the foreground cluster of the non-ground points in its box."""
    out = log_p.copy()
    for det in detections:  # a handful of boxes per frame; the points inside are vectorised
        x0, y0, x1, y1 = det.box_px
        inside = (pixel_uv[:, 0] >= x0) & (pixel_uv[:, 0] <= x1) & (pixel_uv[:, 1] >= y0) & (pixel_uv[:, 1] <= y1)
        cand = np.flatnonzero(inside & ~ground)
        if cand.size == 0:
            continue
        members = cand[foreground_cluster(xyz_m[cand])]
        out[members] += detection_log_prob(det.class_id, det.score)
    m = out.max(axis=1, keepdims=True)
    return out - (m + np.log(np.exp(out - m).sum(axis=1, keepdims=True)))


@dataclass(frozen=True)
class SemanticPoints:
    """The filtered cloud: camera-frame points (N, 3) m and class log-probabilities (N, C)."""

    xyz_cam_m: NDArray[np.float64]
    log_p: NDArray[np.float64]


def semantic_cloud(depth_m: NDArray[np.floating], rays_z1: NDArray[np.float64], seg_prob: NDArray[np.floating],
                   uv_px: NDArray[np.float64], detections: list[Detection2D], seed: int = 0) -> SemanticPoints:
    """The whole edge stage for one RGB-D frame: depth (H, W), rays (H, W, 3), segmentation
    softmax (H, W, C), pixel grid uv_px (H, W, 2), detection boxes."""
    xyz, idx = depth_to_points(depth_m, rays_z1)
    prob = seg_prob.reshape(-1, seg_prob.shape[-1])[idx].astype(np.float64)
    centroid, mean_p, member = voxel_filter(xyz, prob)
    keep = remove_outliers(centroid)
    centroid, mean_p, member = centroid[keep], mean_p[keep], member[keep]
    uv = uv_px.reshape(-1, 2)[idx[member]]
    ground = ground_plane(centroid, np.random.default_rng(seed))
    log_p = fuse_boxes(centroid, uv, np.log(np.maximum(mean_p, 1e-6)), detections, ground)
    return SemanticPoints(centroid, log_p)


def to_messages(points: SemanticPoints, frame_index: int, capture_time_s: float,
                max_points: int = MAX_CLOUD_POINTS) -> list[SemanticCloud]:
    """SemanticCloud messages (≤ max_points each) with the top classes, probabilities × 255."""
    xyz_q = np.clip(np.round(points.xyz_cam_m / QUANTUM_M), -32768, 32767).astype(np.int64)
    top = np.argsort(-points.log_p, axis=1)[:, :TOP_K_CLASSES]
    p = np.exp(np.take_along_axis(points.log_p, top, axis=1))
    p_q = np.floor(p * 255.0).astype(np.int64)  # floor: the quantised sum never exceeds 255
    out = []
    for s in range(0, max(1, xyz_q.shape[0]), max_points):
        sl = slice(s, s + max_points)
        out.append(SemanticCloud.model_construct(
            frame_index=frame_index, capture_time_s=capture_time_s, quantum_m=QUANTUM_M,
            xyz_q=xyz_q[sl].tolist(), class_ids=top[sl].tolist(), class_prob_q=p_q[sl].tolist()))
    return out


class CloudMaker(Protocol):
    """A sensor's depth capability: semantic clouds of some of its frames, at about `rate_hz`.

    The daemon calls `clouds` on its own worker thread (never the perception thread), so a slow
    cloud delays no percept; a source that has one exposes it as `source.clouds`."""

    rate_hz: float

    def clouds(self, frame: SourceFrame) -> list[SemanticCloud]: ...
