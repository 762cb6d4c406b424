"""Stage 2: which detections of one frameset are the same person, under an uncertain calibration.

Each torso keypoint (shoulders, hips) is back-projected to a ray and cut to the depth interval a
person of the expected height range can be at, given the torso's size in the image (reference
parameters, "Calibration / person height range"): the segments of the same person seen from two
cameras pass close to each other even when the poses are off by decimetres. Detections are
merged greedily, closest pairs first, nearest persons first on ties (their segments are shortest,
so the least ambiguous).
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.joints import J
from server.calibration.config import CalibrationSettings
from server.calibration.filter import TORSO, CalibrationDetections

# Torso measures as fractions of body height (reference parameters): shoulder width, hip width,
# torso length (shoulder centre to hip centre).
SHOULDER_RATIO: Final = 0.1753
HIP_RATIO: Final = 0.1526
TORSO_RATIO: Final = 0.2924
# The near bound allows the least-foreshortened torso measure to be tilted by up to 45°.
FORESHORTENING_RAD: Final = np.radians(45.0)
MIN_DEPTH_M: Final = 0.3
# Slack on the height range for torsos met by two cameras' rays: body proportions vary and the
# midpoints of closest points carry the calibration error.
HEIGHT_SLACK_LOW: Final = 0.6
HEIGHT_SLACK_HIGH: Final = 1.4


def depth_interval(
    xn: NDArray[np.float64], height_min_m: float, height_max_m: float
) -> NDArray[np.float64]:
    """Depth (along +Z) interval (N, 2) near, far in metres for persons with keypoints xn (N, 17, 2).

    A measure of true length L that appears l long (normalised units) is at depth L·cosθ / l ≤ L / l;
    the longest-looking measure bounds the depth from above, and from below once its tilt is ≤ 45°.
    """
    ls, rs, lh, rh = (xn[:, J[n]] for n in ("l_shoulder", "r_shoulder", "l_hip", "r_hip"))
    lengths = np.stack([np.linalg.norm(ls - rs, axis=-1), np.linalg.norm(lh - rh, axis=-1),
                        np.linalg.norm(0.5 * (ls + rs) - 0.5 * (lh + rh), axis=-1)], axis=-1)
    ratios = np.array([SHOULDER_RATIO, HIP_RATIO, TORSO_RATIO])
    z_per_m = np.min(ratios / np.maximum(lengths, 1e-6), axis=-1)  # depth per metre of body height
    near = np.maximum(z_per_m * height_min_m * np.cos(FORESHORTENING_RAD), MIN_DEPTH_M)
    far = np.maximum(z_per_m * height_max_m, near + 1e-3)
    return np.stack([near, far], axis=-1)


def torso_segments(
    xn: NDArray[np.float64], depth_m: NDArray[np.float64], T_world_camera: NDArray[np.float64]
) -> NDArray[np.float64]:
    """World segments (N, 4, 2, 3) of the torso keypoints' rays, cut to depth_m (N, 2).

    xn: (N, 17, 2); T_world_camera: (N, 4, 4) the pose of each detection's camera.
    """
    d_cam = np.concatenate([xn[:, TORSO], np.ones((xn.shape[0], len(TORSO), 1))], axis=-1)  # (N, 4, 3)
    d_world = np.einsum("nab,nkb->nka", T_world_camera[:, :3, :3], d_cam)
    c = T_world_camera[:, None, None, :3, 3]
    return c + depth_m[:, None, :, None] * d_world[:, :, None, :]


def segment_closest_points(
    p0: NDArray[np.float64], p1: NDArray[np.float64], q0: NDArray[np.float64], q1: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest points (..., 3) on segments p0–p1 and q0–q1 (..., 3), broadcast (Ericson, RTCD §5.1.9)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.where(denom > 1e-12, denom, 1.0), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, 1e-12)
    a_safe = np.maximum(a, 1e-12)
    s = np.where(t < 0, np.clip(-c / a_safe, 0, 1), np.where(t > 1, np.clip((b - c) / a_safe, 0, 1), s))
    t = np.clip(t, 0, 1)
    point_q = e <= 1e-12  # q degenerates to a point: the closest point of p to it
    s = np.where(point_q, np.clip(-c / a_safe, 0, 1), s)
    t = np.where(point_q, 0.0, t)
    return p0 + s[..., None] * d1, q0 + t[..., None] * d2


def segment_distance(
    p0: NDArray[np.float64], p1: NDArray[np.float64], q0: NDArray[np.float64], q1: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Closest distance between segments p0–p1 and q0–q1 (..., 3), broadcast."""
    a, b = segment_closest_points(p0, p1, q0, q1)
    return np.linalg.norm(a - b, axis=-1)


def implied_heights_m(torso_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Body heights (..., 3) implied by a 3D torso (..., 4, 3) (shoulders l, r, hips l, r) through
    its shoulder width, hip width and torso length."""
    ls, rs, lh, rh = (torso_m[..., k, :] for k in range(4))
    lengths = np.stack([np.linalg.norm(ls - rs, axis=-1), np.linalg.norm(lh - rh, axis=-1),
                        np.linalg.norm(0.5 * (ls + rs) - 0.5 * (lh + rh), axis=-1)], axis=-1)
    return lengths / np.array([SHOULDER_RATIO, HIP_RATIO, TORSO_RATIO])


def pair_costs(
    segments: NDArray[np.float64], camera: NDArray[np.int64], height_min_m: float, height_max_m: float,
) -> NDArray[np.float64]:
    """Mean torso segment distance (N, N) between detections; inf within the same camera and for
    pairs whose closest points make an implausible torso (any implied height outside
    [HEIGHT_SLACK_LOW × min, HEIGHT_SLACK_HIGH × max]): two persons' rays can pass close to each
    other by chance (near a common epipolar plane), but then the torso they meet in is misshapen."""
    s = segments
    cp, cq = segment_closest_points(s[:, None, :, 0], s[:, None, :, 1], s[None, :, :, 0], s[None, :, :, 1])
    cost = np.linalg.norm(cp - cq, axis=-1).mean(axis=-1)  # (N, N)
    h = implied_heights_m(0.5 * (cp + cq))  # (N, N, 3)
    plausible = np.all((h >= HEIGHT_SLACK_LOW * height_min_m) & (h <= HEIGHT_SLACK_HIGH * height_max_m), axis=-1)
    return np.where((camera[:, None] == camera[None, :]) | ~plausible, np.inf, cost)


def greedy_groups(
    cost: NDArray[np.float64], camera: NDArray[np.int64], order: NDArray[np.int64], gate_m: float
) -> list[list[int]]:
    """Groups of detection rows, at most one per camera, by iterative greedy merging: the two groups
    with the lowest mean pairwise cost (average linkage) are merged while that cost is below
    `gate_m` and they share no camera. Ties go to the group seeded by the detection earliest in
    `order` (nearest persons first). Groups with ≥ 2 cameras are returned.

    Merging the globally closest pair first matters when a person is missing in some camera: a
    seed-and-grow pass would hand that camera's detection of the *other* person to the first group
    it comes within the gate of.
    """
    n = cost.shape[0]
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    members: dict[int, list[int]] = {i: [i] for i in range(n)}
    cams: dict[int, set[int]] = {i: {int(camera[i])} for i in range(n)}
    link = np.where(np.isfinite(cost), cost, np.inf).astype(np.float64)
    np.fill_diagonal(link, np.inf)
    size = np.ones(n)
    alive = np.ones(n, dtype=bool)
    while True:
        masked = np.where(alive[:, None] & alive[None, :], link, np.inf)
        flat = int(np.argmin(masked + 1e-9 * rank[:, None]))
        a, b = divmod(flat, n)
        if not masked[a, b] < gate_m:
            break
        if cams[a] & cams[b]:
            link[a, b] = link[b, a] = np.inf
            continue
        if rank[b] < rank[a]:
            a, b = b, a
        # average linkage: the merged group's cost to k is the size-weighted mean of both
        merged = (size[a] * link[a] + size[b] * link[b]) / (size[a] + size[b])
        blocked = np.isinf(link[a]) | np.isinf(link[b])
        link[a] = link[:, a] = np.where(blocked, np.inf, merged)
        link[a, a] = np.inf
        size[a] += size[b]
        alive[b] = False
        members[a] += members.pop(b)
        cams[a] |= cams.pop(b)
    return [sorted(m, key=lambda r: rank[r]) for m in members.values() if len(m) >= 2]


def associate(
    det: CalibrationDetections, T_world_camera: NDArray[np.float64], settings: CalibrationSettings
) -> list[list[int]]:
    """Person hypotheses of one filtered frameset as lists of detection rows (≥ 2 cameras each)."""
    if det.n < 2:
        return []
    depth = depth_interval(det.xn, settings.height_min_m, settings.height_max_m)
    segments = torso_segments(det.xn, depth, T_world_camera[det.camera])
    cost = pair_costs(segments, det.camera, settings.height_min_m, settings.height_max_m)
    order = np.argsort(depth[:, 0], kind="stable")
    return greedy_groups(cost, det.camera, order, settings.max_segment_distance_m)
