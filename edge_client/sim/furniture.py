"""The lab furnished: the building's walls from its floor map and chairs, tables and shelves that
occlude people and move, as axis-aligned boxes with a class (api.semantics).

The floor map (`bonn_lab/map.pgm`) is in its own, unregistered frame. We register it to the
simulated lab by a stated rule: the map's occupied extent is centred on the world origin (the
camera centroid dropped to the floor) with the map's x along world x, and of the four axis flips
the one that leaves the most walkable floor clear of walls is taken. `LabBuilding.T_world_map`
(3, 3) is that 2D transform, so the backend's prior import can use the very same registration.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.semantics import CHAIR, SHELF, TABLE, WALL
from edge_client.sim.bodies import sample_bones
from edge_client.sim.motion import MotionPlans
from edge_client.sim.observe import NoiseModel
from edge_client.sim.scenes import BODY_CLEARANCE_M, GRID_CELL_M, _rasterise_free
from edge_client.sim.world import World

WALL_CELL_M: Final = 0.10  # walls are rasterised to the map's voxel size


@dataclass(frozen=True)
class Move:
    """Box `index` is carried by `dxy_m` (2,) at world time `t_s` (instantly, between two frames)."""

    index: int
    t_s: float
    dxy_m: tuple[float, float]


@dataclass(frozen=True)
class Furniture:
    """Boxes (B, 6) xmin, ymin, zmin, xmax, ymax, zmax in world metres at t = 0, classes (B,)."""

    boxes_m: NDArray[np.float64]
    class_ids: NDArray[np.int64]
    moves: tuple[Move, ...] = ()

    def boxes_at(self, t_s: float) -> NDArray[np.float64]:
        out = self.boxes_m.copy()
        for m in self.moves:
            if t_s >= m.t_s:
                out[m.index, [0, 3]] += m.dxy_m[0]
                out[m.index, [1, 4]] += m.dxy_m[1]
        return out


def _box(x: float, y: float, sx: float, sy: float, h: float) -> list[float]:
    return [x - sx / 2, y - sy / 2, 0.0, x + sx / 2, y + sy / 2, h]


# Lab furniture inside the well-seen floor: desk rows with chairs, two shelves. Tables 0.75 m
# high, chairs as 0.45 × 0.45 × 0.9 m blocks (seat and back), shelves 1.9 m.
_LAB_ITEMS: Final = (
    (_box(-3.0, 1.0, 1.6, 0.8, 0.75), TABLE), (_box(-3.0, 2.1, 0.45, 0.45, 0.9), CHAIR),
    (_box(-3.0, -0.1, 0.45, 0.45, 0.9), CHAIR), (_box(2.0, -1.5, 1.6, 0.8, 0.75), TABLE),
    (_box(2.0, -0.4, 0.45, 0.45, 0.9), CHAIR), (_box(1.2, -2.6, 0.45, 0.45, 0.9), CHAIR),
    (_box(5.0, 2.0, 0.4, 1.8, 1.9), SHELF), (_box(-6.0, -2.5, 0.4, 1.8, 1.9), SHELF),
    (_box(0.0, 3.0, 1.2, 0.7, 0.75), TABLE), (_box(0.0, 4.0, 0.45, 0.45, 0.9), CHAIR),
)
# The chair at row 1 is carried 1.5 m across the room 20 s into the world (carving benchmark).
LAB_CHAIR_MOVE: Final = Move(1, 20.0, (1.5, 1.2))


# The detector of the furnished-lab occlusion benchmark. Real top-down pose models do not go quiet
# on a joint hidden behind a desk: they hallucinate it where the body suggests, with moderate
# confidence. observe.NoiseModel's default (occluded joints at 0.05–0.35, a third missing) lets the
# 0.30 part threshold drop nearly all of them, so the sensor would already ignore what occlusion
# feedback is meant to fix. Here occluded joints come at 0.30–0.60 and 10 % are missing; their
# pixel error stays the default's 3× the visible σ.
HALLUCINATING_DETECTOR: Final = NoiseModel(occluded_conf=(0.30, 0.60), occluded_missing_p=0.10)


def lab_furniture(moving: bool = True) -> Furniture:
    boxes = np.array([b for b, _ in _LAB_ITEMS], dtype=np.float64)
    classes = np.array([c for _, c in _LAB_ITEMS], dtype=np.int64)
    return Furniture(boxes, classes, (LAB_CHAIR_MOVE,) if moving else ())


@dataclass(frozen=True)
class LabBuilding:
    """Wall boxes (W, 6) from the floor map, and the map → world 2D transform T_world_map (3, 3)."""

    wall_boxes_m: NDArray[np.float64]
    T_world_map: NDArray[np.float64]
    height_m: float


def wall_boxes(occupied_xy: NDArray[np.bool_], origin_xy_m: NDArray[np.float64], cell_m: float,
               height_m: float) -> NDArray[np.float64]:
    """Merge occupied cells (nx, ny) into boxes along x runs: (W, 6), from the floor to height_m."""
    pad = np.pad(occupied_xy, ((1, 1), (0, 0))).astype(np.int8)
    d = np.diff(pad, axis=0)  # +1 where a run starts, −1 after it ends (along x, per column y)
    si, sj = np.nonzero(d == 1)
    ei, ej = np.nonzero(d == -1)
    order_s, order_e = np.lexsort((si, sj)), np.lexsort((ei, ej))
    si, sj, ei = si[order_s], sj[order_s], ei[order_e]
    x0 = origin_xy_m[0] + si * cell_m
    x1 = origin_xy_m[0] + ei * cell_m
    y0 = origin_xy_m[1] + sj * cell_m
    return np.column_stack([x0, y0, np.zeros_like(x0), x1, y0 + cell_m, np.full_like(x0, height_m)])


def lab_building(data_dir: Path, walkable: NDArray[np.bool_], grid_origin_xy_m: NDArray[np.float64],
                 height_m: float) -> LabBuilding:
    """Walls of `data_dir/bonn_lab/map.yaml`, registered as the module docstring says."""
    from server.mapping.prior import load_floor_map  # noqa: PLC0415 - the same reader as the backend

    fm = load_floor_map(data_dir / "bonn_lab" / "map.yaml")
    r, c = np.nonzero(fm.occupied)
    xy = fm.pixel_xy_m(r, c)
    center = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    gx = grid_origin_xy_m[0] + GRID_CELL_M * (np.arange(walkable.shape[0]) + 0.5)
    gy = grid_origin_xy_m[1] + GRID_CELL_M * (np.arange(walkable.shape[1]) + 0.5)
    best: tuple[int, NDArray[np.float64]] | None = None
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            T = np.array([[sx, 0.0, -sx * center[0]], [0.0, sy, -sy * center[1]], [0.0, 0.0, 1.0]])
            w = xy @ T[:2, :2].T + T[:2, 2]
            i = np.floor((w[:, 0] - grid_origin_xy_m[0]) / GRID_CELL_M).astype(int)
            j = np.floor((w[:, 1] - grid_origin_xy_m[1]) / GRID_CELL_M).astype(int)
            ok = (i >= 0) & (i < walkable.shape[0]) & (j >= 0) & (j < walkable.shape[1])
            blocked = int(walkable[i[ok], j[ok]].sum())
            if best is None or blocked < best[0]:
                best = (blocked, T)
    assert best is not None
    T = best[1]
    w = xy @ T[:2, :2].T + T[:2, 2]
    lo = np.floor(w.min(axis=0) / WALL_CELL_M) * WALL_CELL_M
    ij = np.floor((w - lo) / WALL_CELL_M).astype(int)
    grid = np.zeros(tuple(ij.max(axis=0) + 1), bool)
    grid[ij[:, 0], ij[:, 1]] = True
    del gx, gy
    return LabBuilding(wall_boxes(grid, lo, WALL_CELL_M, height_m), T, height_m)


class FurnishedLab(World):
    """The lab scene with its walls and furniture: people plan around both, the detector's
    occlusion test sees both, and `static_boxes_at(t)` is the true static geometry at t."""

    def __init__(self, n_persons: int = 4, seed: int = 0, *, n_cameras: int | None = None,
                 data_dir: str | Path | None = None, furniture: Furniture | None = None,
                 sit_fraction: float = 0.0, noise: NoiseModel | None = None) -> None:
        super().__init__("lab", n_persons, seed, n_cameras=n_cameras, data_dir=data_dir,
                         sit_fraction=sit_fraction, noise=noise)
        self.furniture = furniture or lab_furniture()
        self.building = lab_building(self.data_dir, self.scene.free, self.scene.grid_origin_xy_m,
                                     self.scene.height_m)
        # People avoid every place any box ever stands (moved furniture included).
        every = np.concatenate([self.furniture.boxes_at(0.0), self.furniture.boxes_at(np.inf),
                                self.building.wall_boxes_m])
        free = self.scene.free & _rasterise_free(self.scene.grid_origin_xy_m, self.scene.free.shape, every,
                                                 BODY_CLEARANCE_M)
        self.scene = replace(self.scene, boxes_m=self.static_boxes_at(0.0)[0], free=free)
        # Same draws as World.__init__, so people keep their bodies; only the plans change.
        rng = np.random.default_rng([self.seed, 0xB0D])
        sample_bones(rng, n_persons)
        sitter = rng.random(n_persons) < sit_fraction
        self._plans = MotionPlans(self.scene, n_persons, self.seed, sitter)
        self._cache = None

    def static_boxes_at(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Every static box at t_s (walls last): boxes (B, 6), classes (B,)."""
        walls = self.building.wall_boxes_m
        return (np.concatenate([self.furniture.boxes_at(t_s), walls]),
                np.concatenate([self.furniture.class_ids, np.full(len(walls), WALL)]))

    def occluders_at(self, t_s: float) -> NDArray[np.float64]:
        """Furniture where it stands at t_s, and the walls (World.observe uses these)."""
        return self.static_boxes_at(t_s)[0]
