"""The prior map of the empty building: a 2D floor map extruded to the wall height, or a point cloud.

Floor maps follow the ROS map_server convention (`map.yaml` + image): `resolution` m per pixel,
`origin` [x, y, yaw] of the lower-left pixel, dark = occupied (`negate: 0`), a pixel is occupied
when (255 − value) / 255 > `occupied_thresh`, free below `free_thresh`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from api.semantics import FLOOR, WALL
from server.mapping.ply import read_ply
from server.mapping.voxels import SemanticVoxelMap


@dataclass(frozen=True)
class FloorMap:
    """A 2D occupancy map: occupied/free (H, W) with row 0 at the top, metres per pixel, and the
    map-frame position (x, y) and yaw of the lower-left pixel's corner."""

    occupied: NDArray[np.bool_]
    free: NDArray[np.bool_]
    resolution_m: float
    origin_xy_m: NDArray[np.float64]
    origin_yaw_rad: float

    def pixel_xy_m(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.float64]:
        """Map-frame centres (N, 2) of pixels (row, col)."""
        h = self.occupied.shape[0]
        local = np.stack([cols + 0.5, (h - 1 - rows) + 0.5], axis=1) * self.resolution_m
        c, s = np.cos(self.origin_yaw_rad), np.sin(self.origin_yaw_rad)
        return local @ np.array([[c, s], [-s, c]]) + self.origin_xy_m


def load_floor_map(yaml_path: str | Path) -> FloorMap:
    """Read a map_server YAML and the image it names (relative to the YAML)."""
    path = Path(yaml_path)
    meta = yaml.safe_load(path.read_text())
    img = cv2.imread(str(path.parent / meta["image"]), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"cannot read map image {path.parent / meta['image']}")
    return floor_map_from_image(img, meta)


def floor_map_from_image(img: NDArray[np.uint8], meta: dict) -> FloorMap:  # type: ignore[type-arg]
    p = img.astype(np.float64) / 255.0
    occ_p = p if meta.get("negate", 0) else 1.0 - p
    origin = [float(v) for v in meta.get("origin", [0.0, 0.0, 0.0])]
    occupied = occ_p > float(meta.get("occupied_thresh", 0.65))
    free = occ_p < float(meta.get("free_thresh", 0.196))
    yaw = origin[2] if len(origin) > 2 else 0.0
    return FloorMap(occupied, free, float(meta["resolution"]), np.array(origin[:2]), yaw)


def floor_map_voxels(fm: FloorMap, vmap: SemanticVoxelMap, wall_height_m: float,
                     T_world_map: NDArray[np.float64] | None = None,
                     with_floor: bool = True) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Keys (N,) and classes (N,) of the building: occupied pixels extruded from the floor to
    `wall_height_m` as walls, free pixels as one floor layer (z = 0). T_world_map (3, 3): 2D
    rigid transform of the map frame into the world's xy (identity by default)."""
    T = np.eye(3) if T_world_map is None else np.asarray(T_world_map, dtype=np.float64)

    def world_xy(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        r, c = np.nonzero(mask)
        return fm.pixel_xy_m(r, c) @ T[:2, :2].T + T[:2, 2]

    vs = vmap.voxel_m
    wall_xy = world_xy(fm.occupied)
    layers = np.arange(0.5 * vs, wall_height_m, vs)  # voxel-centre heights from the floor up
    walls = np.concatenate([np.column_stack([wall_xy, np.full(len(wall_xy), z)]) for z in layers]) \
        if len(layers) and len(wall_xy) else np.zeros((0, 3))
    wall_keys = np.unique(vmap.keys_of(walls))
    keys, classes = [wall_keys], [np.full(wall_keys.size, WALL)]
    if with_floor:
        floor_xy = world_xy(fm.free)
        floor_pts = np.column_stack([floor_xy, np.zeros(len(floor_xy))])
        floor_keys = np.setdiff1d(vmap.keys_of(floor_pts), wall_keys)
        keys.append(floor_keys)
        classes.append(np.full(floor_keys.size, FLOOR))
    return np.concatenate(keys), np.concatenate(classes).astype(np.int64)


def ply_voxels(data: bytes, vmap: SemanticVoxelMap,
               default_class: int = WALL) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Keys and classes of a PLY point cloud of the building (world frame); a `label` property
    gives each point's class, else `default_class`. A voxel takes the class of most of its points."""
    xyz, label = read_ply(data)
    keys = vmap.keys_of(xyz)
    if label is None:
        lab = np.full(keys.size, default_class, np.int64)
    else:
        lab = np.clip(label, 0, vmap.n_classes - 1)
    pair = np.unique(np.stack([keys, lab], 1), axis=0, return_counts=True)
    (kl, counts) = pair
    order = np.lexsort((-counts, kl[:, 0]))
    kl = kl[order]
    first = np.concatenate([[True], kl[1:, 0] != kl[:-1, 0]])
    return kl[first, 0], kl[first, 1]


def import_prior(vmap: SemanticVoxelMap, keys: NDArray[np.int64], classes: NDArray[np.int64]) -> int:
    """Add prior voxels to the map; returns how many."""
    vmap.add_prior(keys, classes)
    return int(keys.size)
