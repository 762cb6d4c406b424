"""Pure geometry for the 3D view: frustum shape, poses as quaternions, skeleton and trail segments.

Everything here is numpy in, numpy out, in the world frame (z up, metres); nothing touches viser.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
import viser.transforms as vtf
from numpy.typing import NDArray

from api.camera import Intrinsics
from api.joints import BONES, COCO_EDGES, N_BODY, NECK, PELVIS, B

# COCO's drawing edges plus the body-model bones that involve neck or pelvis, which COCO lacks.
SKELETON_EDGES: Final = np.array(
    [*COCO_EDGES, *((a, b) for a, b, _, _ in BONES if NECK in (a, b) or PELVIS in (a, b))],
    dtype=np.int64,
)

# A label sits this far above the highest known joint so it never covers the head.
LABEL_LIFT_M: Final = 0.25


def frustum_fov_aspect(intrinsics: Intrinsics) -> tuple[float, float]:
    """(vertical field of view in radians, width / height) of a pinhole camera, as viser wants them."""
    fy = intrinsics.K_matrix()[1, 1]
    fov_rad = 2.0 * float(np.arctan2(0.5 * intrinsics.height_px, fy))
    return fov_rad, intrinsics.width_px / intrinsics.height_px


def pose_wxyz_position(
    T_world_camera: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Split a 4×4 rigid T_world_camera into (wxyz quaternion (4,), position_world_m (3,))."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    return vtf.SO3.from_matrix(T[:3, :3]).wxyz, T[:3, 3].copy()


def joints_array(joints_xyz_m: Sequence[Sequence[float] | None]) -> NDArray[np.float64]:
    """Person3D.joints_xyz_m -> shape (19, 3), NaN for unknown joints.

    Rows that are null, not of length 3, or beyond the 19 body joints count as unknown, so one bad
    row from the fuser costs that joint, not the frame.
    """
    xyz = np.full((N_BODY, 3), np.nan, dtype=np.float64)
    for i, row in enumerate(joints_xyz_m[:N_BODY]):
        if row is not None and len(row) == 3:
            xyz[i] = row
    return xyz


def skeleton_segments(xyz_world_m: NDArray[np.float64]) -> NDArray[np.float32]:
    """Bones whose both ends are known: joints (19, 3) with NaN -> segments (N, 2, 3), N ≥ 0."""
    ends = xyz_world_m[SKELETON_EDGES]  # (E, 2, 3)
    known = np.all(np.isfinite(ends), axis=(1, 2))
    return ends[known].astype(np.float32)


def label_position(xyz_world_m: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Where the id label goes: above the head (nose, else neck, else the mean of known joints).

    Returns shape (3,), or None when no joint is known.
    """
    known = np.all(np.isfinite(xyz_world_m), axis=1)
    if not known.any():
        return None
    for j in (B["nose"], NECK):
        if known[j]:
            anchor = xyz_world_m[j].copy()
            break
    else:
        anchor = xyz_world_m[known].mean(axis=0)
    anchor[2] = xyz_world_m[known, 2].max() + LABEL_LIFT_M
    return anchor


def trail_anchor(xyz_world_m: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The point a trail follows: the pelvis, else the mean of the hips; None when neither is known."""
    if np.all(np.isfinite(xyz_world_m[PELVIS])):
        return xyz_world_m[PELVIS].copy()
    hips = xyz_world_m[[B["l_hip"], B["r_hip"]]]
    known = np.all(np.isfinite(hips), axis=1)
    return hips[known].mean(axis=0) if known.any() else None


def polyline_segments(points_world_m: NDArray[np.float64]) -> NDArray[np.float32]:
    """A polyline (M, 3) as consecutive segments (M-1, 2, 3) (empty when M < 2)."""
    p = np.asarray(points_world_m, dtype=np.float32).reshape(-1, 3)
    return np.stack([p[:-1], p[1:]], axis=1)


# Viewing direction of the initial view (from the scene towards the eye), and viser's default
# vertical field of view, which a new browser starts with.
VIEW_DIRECTION: Final = np.array([1.0, -1.0, 0.8]) / np.linalg.norm([1.0, -1.0, 0.8])
VIEWER_FOV_RAD: Final = np.deg2rad(75.0)
LOOK_AT_HEIGHT_M: Final = 1.0


def initial_view(
    centres_world_m: NDArray[np.float64],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(eye position, look-at point) framing every camera centre (N, 3): the eye looks down at the
    centres' middle from far enough that a sphere around them fits the field of view with margin."""
    c = np.atleast_2d(np.asarray(centres_world_m, dtype=np.float64))
    look_at = c.mean(axis=0)
    look_at[2] = LOOK_AT_HEIGHT_M
    radius_m = max(1.0, float(np.linalg.norm(c - look_at, axis=1).max()))
    distance_m = 1.15 * radius_m / np.sin(VIEWER_FOV_RAD / 2)
    eye = look_at + distance_m * VIEW_DIRECTION
    ex, ey, ez = (float(v) for v in eye)
    lx, ly, lz = (float(v) for v in look_at)
    return (ex, ey, ez), (lx, ly, lz)
