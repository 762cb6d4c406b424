"""Which joints a sensor cannot see: the camera → joint ray meets the occupied map.

Reference parameters (Backend: human pose, occlusion): a joint is occluded in a view when its ray
meets ≥ 2 occupied voxels, skipping the first 10 near the camera (the sensor's own mount, the
wall or ceiling it hangs on). The joint's own voxel is never counted.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from server.mapping.raytrace import count_occupied
from server.mapping.voxels import SemanticVoxelMap

OCCLUDED_MIN_VOXELS: Final = 2
SKIP_NEAR_VOXELS: Final = 10


def occluded(vmap: SemanticVoxelMap, camera_center_world_m: NDArray[np.float64],
             xyz_world_m: NDArray[np.float64], min_voxels: int = OCCLUDED_MIN_VOXELS,
             skip_near: int = SKIP_NEAR_VOXELS) -> NDArray[np.bool_]:
    """Occlusion of points xyz_world_m (..., 3) seen from camera_center_world_m (3,) -> (...,) bool.
    Non-finite points are not occluded."""
    xyz = np.asarray(xyz_world_m, dtype=np.float64)
    flat = xyz.reshape(-1, 3)
    ok = np.all(np.isfinite(flat), axis=1)
    out = np.zeros(flat.shape[0], bool)
    if ok.any() and vmap.n_voxels:
        n = count_occupied(vmap.index.table, vmap.index.row_keys, vmap.occupied(),
                           vmap.grid_m(camera_center_world_m), vmap.grid_m(flat[ok]), vmap.voxel_m,
                           skip_near, min_voxels, vmap.index.presence())
        out[ok] = n >= min_voxels
    return out.reshape(xyz.shape[:-1])
