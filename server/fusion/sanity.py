"""Plausibility checks on triangulated persons (reference parameters, "sanity")."""

from __future__ import annotations

import warnings
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.joints import PELVIS, J

# Reference parameters, "Backend: human pose" → sanity.
MAX_JOINT_ROOT_DIST_M: Final = 2.0
MAX_FEET_ABOVE_FLOOR_M: Final = 0.5
MERGE_MEAN_DIST_M: Final = 0.20


def root_position(xyz_body: NDArray[np.float64]) -> NDArray[np.float64]:
    """Root (K, 3): the pelvis where known, else the median of the valid joints (NaN if none)."""
    pelvis = xyz_body[:, PELVIS]
    if np.all(np.isfinite(pelvis)):  # the common case; nanmedian costs ~0.5 ms a frameset
        return pelvis.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN persons give NaN, as documented
        med = np.nanmedian(xyz_body, axis=1) if xyz_body.shape[0] else np.zeros((0, 3))
    return np.where(np.isfinite(pelvis[:, :1]), pelvis, med)


def far_joints(xyz_body: NDArray[np.float64], max_dist_m: float = MAX_JOINT_ROOT_DIST_M) -> NDArray[np.bool_]:
    """(K, 19) joints farther than `max_dist_m` from the person's root."""
    d = np.linalg.norm(xyz_body - root_position(xyz_body)[:, None, :], axis=-1)
    return np.isfinite(d) & (d > max_dist_m)


def feet_off_floor(
    xyz_coco: NDArray[np.float64], floor_z_m: float | None, max_height_m: float = MAX_FEET_ABOVE_FLOOR_M
) -> NDArray[np.bool_]:
    """(K,) persons whose lowest known ankle is more than `max_height_m` above the floor (world z-up).

    Always False when the floor height is unknown or no ankle is known.
    """
    if floor_z_m is None:
        return np.zeros(xyz_coco.shape[0], dtype=bool)
    ankles = xyz_coco[:, [J["l_ankle"], J["r_ankle"]], 2]
    low = np.min(np.where(np.isfinite(ankles), ankles, np.inf), axis=1)
    return np.isfinite(low) & (low - floor_z_m > max_height_m)


def mean_joint_distance(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean distance over joints known in both: a (K, J, 3), b (L, J, 3) -> (K, L); inf if none shared."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    ok = np.isfinite(d)
    n = ok.sum(axis=-1)
    out = np.where(ok, d, 0.0).sum(axis=-1) / np.maximum(n, 1)
    return np.where(n > 0, out, np.inf)


def duplicates(
    xyz: NDArray[np.float64], support: NDArray[np.float64], merge_dist_m: float = MERGE_MEAN_DIST_M
) -> NDArray[np.bool_]:
    """(K,) persons to drop because a better-supported one is within `merge_dist_m` mean joint distance.

    support: (K,) e.g. the number of triangulated joints; ties keep the lower index.
    """
    K = xyz.shape[0]
    drop = np.zeros(K, dtype=bool)
    if K < 2:
        return drop
    D = mean_joint_distance(xyz, xyz)
    order = np.lexsort((np.arange(K), -support))
    for i in order:  # sequential: a dropped person must not remove others
        if drop[i]:
            continue
        close = (D[i] < merge_dist_m) & ~drop
        close[i] = False
        drop |= close
    return drop
