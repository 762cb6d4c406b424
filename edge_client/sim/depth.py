"""Simulated RGB-D: depth and a noisy semantic segmentation rendered from the world's geometry.

Geometry: the floor (z = 0), the ceiling, static boxes with classes (walls, furniture) and people
as spheres on their joints. Per pixel of a grid every `stride_px` pixels of the streamed image:
the nearest hit along the pixel's ray (lens distortion included). Noise:
- depth σ = a + b·z² (structured-light / stereo RGB-D sensors; Khoshelham & Elberink 2012 give
  the quadratic growth; a, b chosen for a RealSense-class sensor: 1.9 mm + 1.2 mm/m²);
- missing returns: a fixed share at random plus everything beyond the range;
- segmentation: the true class gets a probability in `true_prob`, the rest is spread; with
  probability `label_flip_p` a random wrong class takes the peak instead.
Randomness comes from (seed, camera index, frame index), like the keypoint detector.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Protocol

import numba
import numpy as np
from numpy.typing import NDArray

from api.messages import SemanticCloud
from api.semantics import CEILING, CHAIR, FLOOR, N_CLASSES, PERSON, SHELF, TABLE
from edge_client.perception.cloud import CLOUD_RATE_HZ, Detection2D, semantic_cloud, to_messages
from edge_client.sim.scenes import SimCamera
from edge_client.sources.base import SourceFrame

PERSON_SPHERE_M: Final = 0.13
_CHUNK: Final = 2048


@dataclass(frozen=True)
class DepthNoise:
    sigma_a_m: float = 0.0019
    sigma_b_per_m: float = 0.0012
    missing_p: float = 0.05
    max_range_m: float = 12.0  # reference parameters: semantic cloud depth 0.3–12 m
    min_range_m: float = 0.3
    label_flip_p: float = 0.10
    true_prob: tuple[float, float] = (0.55, 0.95)
    stride_px: int = 4


@dataclass(frozen=True)
class DepthFrame:
    """One rendered frame on the pixel grid (H, W) (every stride-th pixel of the streamed image).

    depth_m (H, W): measured z along the camera's +Z, 0 = no return; true_class (H, W) the class
    of what was hit (-1 = nothing); seg_prob (H, W, C) the simulated segmentation softmax;
    rays_z1 (H, W, 3): camera-frame ray per pixel scaled to z = 1 (point = depth · ray);
    uv_px (H, W, 2) the pixels.
    """

    depth_m: NDArray[np.float32]
    true_class: NDArray[np.int16]
    seg_prob: NDArray[np.float32]
    rays_z1: NDArray[np.float64]
    uv_px: NDArray[np.float64]


def pixel_rays(camera: SimCamera, stride_px: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """uv_px (H, W, 2) of the grid and its camera-frame rays with z = 1 (H, W, 3)."""
    u = np.arange(stride_px / 2, camera.intrinsics.width_px, stride_px)
    v = np.arange(stride_px / 2, camera.intrinsics.height_px, stride_px)
    U, V = np.meshgrid(u, v)
    uv = np.stack([U, V], -1)
    xn = camera.model.undistort_to_normalised(uv)
    return uv, np.concatenate([xn, np.ones((*xn.shape[:-1], 1))], -1)


@numba.njit(cache=True, parallel=True)
def _nearest_box(origin: NDArray[np.float64], dirs: NDArray[np.float64],
                 boxes: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Per ray the entry t of the nearest box it enters in front of the origin (inf: none)."""
    n = dirs.shape[0]
    t_best = np.full(n, np.inf)
    idx = np.full(n, -1, np.int64)
    for r in numba.prange(n):
        for b in range(boxes.shape[0]):
            t_in, t_out = -np.inf, np.inf
            for a in range(3):
                d = dirs[r, a]
                if d == 0.0:
                    if origin[a] < boxes[b, a] or origin[a] > boxes[b, a + 3]:
                        t_in = np.inf
                    continue
                t0 = (boxes[b, a] - origin[a]) / d
                t1 = (boxes[b, a + 3] - origin[a]) / d
                if t0 > t1:
                    t0, t1 = t1, t0
                t_in = max(t_in, t0)
                t_out = min(t_out, t1)
            if t_in <= t_out and t_in > 0 and t_in < t_best[r]:
                t_best[r] = t_in
                idx[r] = b
    return t_best, idx


def ray_hits(origin_m: NDArray[np.float64], dirs_m: NDArray[np.float64], boxes_m: NDArray[np.float64],
             box_class: NDArray[np.int64], spheres_m: NDArray[np.float64], ceiling_m: float
             ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Nearest hit parameter t (N,) (point = origin + t·dir; inf = none) and its class (N,) of rays
    dirs_m (N, 3) from origin_m (3,): floor, ceiling, boxes (B, 6) and spheres (S, 3)."""
    n = dirs_m.shape[0]
    t_best = np.full(n, np.inf)
    cls = np.full(n, -1, np.int64)
    dz = dirs_m[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        for z, c in ((0.0, FLOOR), (ceiling_m, CEILING)):
            t = (z - origin_m[2]) / dz
            hit = (t > 0) & (t < t_best)
            t_best[hit], cls[hit] = t[hit], c
        if len(boxes_m):
            tb, b = _nearest_box(np.asarray(origin_m, np.float64), np.ascontiguousarray(dirs_m),
                                 np.ascontiguousarray(boxes_m, dtype=np.float64))
            better = tb < t_best
            t_best[better], cls[better] = tb[better], box_class[b[better]]
        for s in range(0, n, _CHUNK):
            sl = slice(s, s + _CHUNK)
            if len(spheres_m):
                oc = origin_m - spheres_m  # (S, 3)
                d = dirs_m[sl]
                bq = d @ oc.T  # (chunk, S)
                disc = bq * bq - (np.sum(oc * oc, 1) - PERSON_SPHERE_M**2)[None, :] * np.sum(d * d, 1)[:, None]
                ts = np.where(disc > 0, (-bq - np.sqrt(np.maximum(disc, 0))) / np.sum(d * d, 1)[:, None], np.inf)
                ts = np.where(ts > 0, ts, np.inf).min(1)
                better = ts < t_best[sl]
                t_best[sl] = np.where(better, ts, t_best[sl])
                cls[sl] = np.where(better, PERSON, cls[sl])
    return t_best, cls


def render_depth(camera: SimCamera, boxes_m: NDArray[np.float64], box_class: NDArray[np.int64],
                 joints_world_m: NDArray[np.float64], ceiling_m: float, seed: int, frame_index: int,
                 noise: DepthNoise | None = None) -> DepthFrame:
    """Depth and segmentation of `camera` seeing boxes (B, 6) and people joints (P, J, 3)."""
    nz = noise or DepthNoise()
    rng = np.random.default_rng([seed, 0xDE9, camera.index, frame_index])
    uv, rays = pixel_rays(camera, nz.stride_px)
    H, W = rays.shape[:2]
    R = camera.T_world_camera[:3, :3]
    dirs = rays.reshape(-1, 3) @ R.T  # world, with z_cam = 1 per unit t
    t, cls = ray_hits(camera.model.center_world_m, dirs, boxes_m, box_class,
                      joints_world_m.reshape(-1, 3), ceiling_m)
    z = t  # camera-frame depth: the rays have z_cam = 1
    z_noisy = z + (nz.sigma_a_m + nz.sigma_b_per_m * z * z) * rng.standard_normal(z.shape)
    ok = np.isfinite(z) & (z > nz.min_range_m) & (z < nz.max_range_m) & (rng.random(z.shape) >= nz.missing_p)
    depth = np.where(ok, z_noisy, 0.0).astype(np.float32)
    # Segmentation softmax: peak on the true class (or, sometimes, a wrong one).
    peak = np.where(cls >= 0, cls, 0)
    flip = rng.random(peak.shape) < nz.label_flip_p
    wrong = (peak + rng.integers(1, N_CLASSES, peak.shape)) % N_CLASSES
    peak = np.where(flip, wrong, peak)
    p_peak = rng.uniform(*nz.true_prob, peak.shape)
    seg = np.repeat(((1.0 - p_peak) / (N_CLASSES - 1))[:, None], N_CLASSES, 1)
    seg[np.arange(peak.size), peak] = p_peak
    return DepthFrame(depth.reshape(H, W), np.where(ok, cls, -1).astype(np.int16).reshape(H, W),
                      seg.astype(np.float32).reshape(H, W, N_CLASSES), rays, uv)


def box_detections(camera: SimCamera, boxes_m: NDArray[np.float64], box_class: NDArray[np.int64],
                   classes: tuple[int, ...], score: float = 0.8, min_side_px: float = 8.0
                   ) -> list[tuple[tuple[float, float, float, float], int, float]]:
    """What an object detector reports for boxes of `classes`: (image box x0, y0, x1, y1, class,
    score) for each box whose 8 corners are all in front of the camera and whose image extent is
    at least `min_side_px` (the simulator does not model detector misses for furniture)."""
    sel = np.flatnonzero(np.isin(box_class, classes))
    if sel.size == 0:
        return []
    b = boxes_m[sel]
    corners = np.stack([b[:, [i, j, k]] for i in (0, 3) for j in (1, 4) for k in (2, 5)], axis=1)  # (n, 8, 3)
    front = np.all(camera.model.world_to_camera(corners)[..., 2] > 0.3, axis=1)
    sel, corners = sel[front], corners[front]
    if sel.size == 0:
        return []
    uv = camera.model.project(corners)
    w, h = camera.intrinsics.width_px, camera.intrinsics.height_px
    lo = np.clip(np.nanmin(uv, axis=1), 0, [w - 1, h - 1])
    hi = np.clip(np.nanmax(uv, axis=1), 0, [w - 1, h - 1])
    ok = np.all((hi - lo) >= min_side_px, axis=1)
    return [((float(lo[i, 0]), float(lo[i, 1]), float(hi[i, 0]), float(hi[i, 1])), int(box_class[sel[i]]), score)
            for i in np.flatnonzero(ok)]


class StaticGeometry(Protocol):
    """What SimRGBD needs of a world: its cameras, people and true static boxes at a time
    (edge_client.sim.furniture.FurnishedLab is one)."""

    cameras: Any
    seed: int
    scene: Any  # .height_m: the ceiling

    def static_boxes_at(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]: ...

    def joints_world_m(self, t_s: float) -> NDArray[np.float64]: ...


# Furniture an object detector reports boxes for (the rest is left to the segmentation).
DETECTED_CLASSES: Final = (CHAIR, TABLE, SHELF)


class SimRGBD:
    """The depth side of one simulated RGB-D camera: depth, segmentation and detection boxes of the
    world at time t, rendered on the pixel grid, and the semantic clouds the sensor makes of them
    (edge_client.perception.cloud.CloudMaker, for the daemon)."""

    rate_hz: float = CLOUD_RATE_HZ

    def __init__(self, world: StaticGeometry, camera_id: str, noise: DepthNoise | None = None) -> None:
        self.world = world
        self.camera = world.cameras[camera_id]
        self.noise = noise or DepthNoise()

    def render(self, t_s: float, frame_index: int) -> tuple[DepthFrame, list[Detection2D]]:
        boxes, classes = self.world.static_boxes_at(t_s)
        frame = render_depth(self.camera, boxes, classes, self.world.joints_world_m(t_s),
                             self.world.scene.height_m, self.world.seed, frame_index, self.noise)
        return frame, [Detection2D(*d) for d in box_detections(self.camera, boxes, classes, DETECTED_CLASSES)]

    def clouds(self, frame: SourceFrame) -> list[SemanticCloud]:
        """The semantic cloud of a simulated source frame (its `extra["sim_time_s"]` is the world time),
        through the real edge stage, as messages."""
        depth, detections = self.render(float(frame.extra["sim_time_s"]), frame.frame_index)
        points = semantic_cloud(depth.depth_m, depth.rays_z1, depth.seg_prob, depth.uv_px, detections,
                                seed=frame.frame_index)
        return to_messages(points, frame.frame_index, frame.capture_time_s)
