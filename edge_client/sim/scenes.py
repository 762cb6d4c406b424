"""Static geometry of a simulated space: cameras, furniture boxes, seats and the walkable floor.

World frame: z up, metres, floor at z = 0. Furniture boxes are axis-aligned, stored as
`boxes_m` shape (B, 6) = xmin, ymin, zmin, xmax, ymax, zmax. The walkable floor is a boolean grid
(`free`, shape (nx, ny), cell `cell_m`, cell (0, 0) has its lower corner at `grid_origin_xy_m`):
people only plan waypoints and straight walks over free cells, so it encodes the room's walls,
the furniture (inflated by a body radius) and, in the lab, the floor area the cameras see.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import yaml
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from api.camera import CameraModel, Intrinsics

# The lab's sensors hang at one height (../shared/data/bonn_lab/README.md: "mounted at about 2.6 m").
LAB_MOUNT_HEIGHT_M: Final = 2.6
# Room scene (issue 2 / brief): about 6 × 8 m, 2.8 m high, cameras on the walls at ~2.5 m.
ROOM_SIZE_XY_M: Final = (6.0, 8.0)
ROOM_HEIGHT_M: Final = 2.8
ROOM_CAMERA_HEIGHT_M: Final = 2.5
ROOM_CAMERA_INSET_M: Final = 0.15  # cameras sit this far inside the walls
LOOK_AT_HEIGHT_M: Final = 1.0  # cameras aim at the room centre at torso height
# A walking body's footprint radius plus clearance; furniture is inflated by it for planning.
BODY_CLEARANCE_M: Final = 0.35
GRID_CELL_M: Final = 0.1
# Streamed resolution of the room's built-in lens when the lab data is absent: a typical VGA
# webcam (f ≈ 520 px ≈ 63° horizontal FoV, mild barrel distortion).
BUILTIN_INTRINSICS: Final = Intrinsics(
    K=[[520.0, 0.0, 319.5], [0.0, 520.0, 239.5], [0.0, 0.0, 1.0]],
    distortion=[-0.05, 0.01, 0.0, 0.0, 0.0],
    width_px=640,
    height_px=480,
)
# A point of the lab floor is walkable when a standing person there is fully seen by this many cameras.
LAB_MIN_VIEWS: Final = 3


@dataclass(frozen=True)
class SimCamera:
    """One simulated camera.

    T_world_camera: shape (4, 4), OpenCV camera frame (+Z forward, +Y down) to the z-up world.
    model: the numeric camera (api.camera.CameraModel) used for every projection.
    """

    camera_id: str
    index: int
    intrinsics: Intrinsics
    T_world_camera: NDArray[np.float64]
    model: CameraModel


@dataclass(frozen=True)
class Seat:
    """A chair: where the pelvis goes when sitting (xy_m, shape (2,)) and the facing yaw (rad)."""

    xy_m: NDArray[np.float64]
    yaw_rad: float


@dataclass(frozen=True)
class Scene:
    """Static geometry; see the module docstring for the frames and the grid layout."""

    name: str
    cameras: dict[str, SimCamera]
    boxes_m: NDArray[np.float64]  # (B, 6) occluding furniture, axis-aligned
    seats: tuple[Seat, ...]
    free: NDArray[np.bool_]  # (nx, ny) walkable floor cells
    grid_origin_xy_m: NDArray[np.float64]  # (2,)
    cell_m: float
    height_m: float  # ceiling

    @property
    def bounds_xy_m(self) -> NDArray[np.float64]:
        """(2, 2) [[xmin, ymin], [xmax, ymax]] of the walkable grid."""
        lo = self.grid_origin_xy_m
        return np.stack([lo, lo + self.cell_m * np.array(self.free.shape, dtype=np.float64)])

    def is_free(self, xy_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Walkability of floor points xy_m (..., 2) -> (...,); outside the grid is not free."""
        ij = np.floor((xy_m - self.grid_origin_xy_m) / self.cell_m).astype(np.int64)
        nx, ny = self.free.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        i = np.minimum(np.maximum(ij[..., 0], 0), nx - 1)
        j = np.minimum(np.maximum(ij[..., 1], 0), ny - 1)
        return inside & self.free[i, j]


def look_at(center_world_m: NDArray[np.float64], target_world_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """T_world_camera (4, 4) of an OpenCV camera at `center_world_m` (3,) aimed at `target_world_m` (3,).

    The image x axis stays horizontal (no roll) in the z-up world.
    """
    z = target_world_m - center_world_m
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = center_world_m
    return T


def default_data_dir() -> Path:
    """../shared/data relative to the repository root that holds this file."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def load_lab_intrinsics(lab_dir: Path) -> dict[str, Intrinsics]:
    """Per camera id, the lab lens scaled to the streamed resolution of the extrinsics file."""
    intr = yaml.safe_load((lab_dir / "camera_intrinsics.yaml").read_text())
    extr = yaml.safe_load((lab_dir / "camera_extrinsics_reference.yaml").read_text())
    out: dict[str, Intrinsics] = {}
    for cam_id, v in intr.items():
        fx, fy, cx, cy = v["intrinsics"]
        w, h = v["resolution"]
        calib = Intrinsics(
            K=[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
            distortion=[float(d) for d in v["distortion_coeffs"]],
            width_px=int(w),
            height_px=int(h),
        )
        sw, sh = extr[cam_id]["resolution"]
        out[cam_id] = calib.scaled_to(int(sw), int(sh))
    return out


def project_in_image(
    model: CameraModel, xyz_world_m: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Distorted pixels uv_px (..., 2), camera depth z_m (...,) and an in-image mask (...,).

    A point counts as in the image when it is in front of the camera, its distorted pixel lies in
    the image and its undistorted (pinhole) pixel lies within a quarter image size of it: the
    radial polynomial folds far off-axis points back into the frame, which a lens does not.
    """
    xyz_cam = model.world_to_camera(np.asarray(xyz_world_m, dtype=np.float64))
    z = xyz_cam[..., 2]
    uv = model.project_camera(xyz_cam)
    pin = model.normalised_to_pixels(xyz_cam[..., :2] / np.where(z > 0.01, z, 1.0)[..., None])
    w, h = model.width_px, model.height_px
    inside = (z > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0)
    inside &= uv[..., 1] <= h - 1
    inside &= (np.abs(pin[..., 0] - 0.5 * w) < 0.75 * w) & (np.abs(pin[..., 1] - 0.5 * h) < 0.75 * h)
    return uv, z, inside


def _sorted_ids(ids: list[str]) -> list[str]:
    return sorted(ids, key=lambda s: int(s.split("_")[-1]))


def _make_cameras(intrinsics: list[Intrinsics], poses: list[NDArray[np.float64]]) -> dict[str, SimCamera]:
    return {
        f"cam_{i}": SimCamera(f"cam_{i}", i, K, T, CameraModel(K, T))
        for i, (K, T) in enumerate(zip(intrinsics, poses, strict=True))
    }


def _rasterise_free(
    origin_xy_m: NDArray[np.float64], shape: tuple[int, int], boxes_m: NDArray[np.float64], margin_m: float
) -> NDArray[np.bool_]:
    """Free cells (nx, ny): cell centres not inside any box footprint inflated by `margin_m`."""
    cx = origin_xy_m[0] + GRID_CELL_M * (np.arange(shape[0]) + 0.5)
    cy = origin_xy_m[1] + GRID_CELL_M * (np.arange(shape[1]) + 0.5)
    X, Y = np.meshgrid(cx, cy, indexing="ij")
    free = np.ones(shape, dtype=bool)
    for b in boxes_m:
        free &= ~(
            (X > b[0] - margin_m) & (X < b[3] + margin_m) & (Y > b[1] - margin_m) & (Y < b[4] + margin_m)
        )
    return free


def room_camera_positions(n_cameras: int) -> NDArray[np.float64]:
    """(n, 3) wall mounting points: the 4 corners first, then wall midpoints, then quarter points."""
    if not 1 <= n_cameras <= 16:
        raise ValueError(f"room scene takes 1–16 cameras, got {n_cameras}")
    sx, sy = ROOM_SIZE_XY_M
    a = ROOM_CAMERA_INSET_M
    lo_x, hi_x, lo_y, hi_y = a, sx - a, a, sy - a
    corners = [(lo_x, lo_y), (hi_x, hi_y), (hi_x, lo_y), (lo_x, hi_y)]
    mids = [(sx / 2, lo_y), (sx / 2, hi_y), (lo_x, sy / 2), (hi_x, sy / 2)]
    quarters = [
        (sx / 4, lo_y), (3 * sx / 4, hi_y), (hi_x, sy / 4), (lo_x, 3 * sy / 4),
        (3 * sx / 4, lo_y), (sx / 4, hi_y), (hi_x, 3 * sy / 4), (lo_x, sy / 4),
    ]
    xy = np.array((corners + mids + quarters)[:n_cameras], dtype=np.float64)
    return np.concatenate([xy, np.full((n_cameras, 1), ROOM_CAMERA_HEIGHT_M)], axis=1)


# Room furniture (axis-aligned boxes, metres): two tables, a tall shelf on the west wall and a
# pillar, placed so that every camera has some of the floor hidden behind something.
_ROOM_BOXES: Final = np.array(
    [
        [1.2, 2.0, 0.0, 2.8, 2.8, 0.75],  # table
        [3.6, 5.0, 0.0, 4.4, 6.6, 0.75],  # table
        [0.0, 4.6, 0.0, 0.45, 6.0, 1.9],  # shelf against the west wall
        [3.9, 2.9, 0.0, 4.3, 3.3, ROOM_HEIGHT_M],  # pillar
        [5.4, 0.6, 0.0, 6.0, 1.6, 1.1],  # cabinet
    ],
    dtype=np.float64,
)
# Chairs: pelvis 0.45 m off the table edge (clear of the planning margin), facing the table.
_ROOM_SEATS: Final = (
    Seat(np.array([2.0, 1.55]), np.pi / 2),
    Seat(np.array([2.0, 3.25]), -np.pi / 2),
    Seat(np.array([3.15, 5.8]), 0.0),
    Seat(np.array([4.85, 5.8]), np.pi),
)


def room_scene(n_cameras: int, data_dir: Path | None) -> Scene:
    """The 6 × 8 × 2.8 m room with `n_cameras` (1–16) wall cameras aimed at the centre.

    Lenses are the lab's real ones (camera i uses lab camera i mod 20, scaled to its streamed
    resolution) when `data_dir / "bonn_lab"` exists, else `BUILTIN_INTRINSICS`.
    """
    lab_dir = None if data_dir is None else data_dir / "bonn_lab"
    if lab_dir is not None and (lab_dir / "camera_intrinsics.yaml").is_file():
        lab = load_lab_intrinsics(lab_dir)
        ids = _sorted_ids(list(lab))
        intr = [lab[ids[i % len(ids)]] for i in range(n_cameras)]
    else:
        intr = [BUILTIN_INTRINSICS] * n_cameras
    target = np.array([ROOM_SIZE_XY_M[0] / 2, ROOM_SIZE_XY_M[1] / 2, LOOK_AT_HEIGHT_M])
    poses = [look_at(c, target) for c in room_camera_positions(n_cameras)]
    origin = np.zeros(2)
    shape = (round(ROOM_SIZE_XY_M[0] / GRID_CELL_M), round(ROOM_SIZE_XY_M[1] / GRID_CELL_M))
    free = _rasterise_free(origin, shape, _ROOM_BOXES, BODY_CLEARANCE_M)
    # Keep people a body radius off the walls as well.
    wall = round(BODY_CLEARANCE_M / GRID_CELL_M)
    free[:wall] = free[-wall:] = False
    free[:, :wall] = free[:, -wall:] = False
    return Scene(
        "room", _make_cameras(intr, poses), _ROOM_BOXES.copy(), _ROOM_SEATS, free, origin,
        GRID_CELL_M, ROOM_HEIGHT_M,
    )


def fit_floor_frame(
    centers_m: NDArray[np.float64], optical_axes: NDArray[np.float64], mount_height_m: float
) -> NDArray[np.float64]:
    """T_world_ref (4, 4) placing a z-up world on the floor below cameras that share one height.

    centers_m, optical_axes: shape (N, 3) in any reference frame (the lab: cam_0's optical frame).
    The camera centres are fitted by a plane (least squares, SVD); its normal, oriented against
    the mean optical axis (ceiling cameras look down), is world +z; the floor is that plane moved
    `mount_height_m` down. World x is the centres' principal in-plane direction (the lab's long
    axis), signed so that cam_0 (row 0) has x ≤ 0; the origin is the centroid dropped to the floor.
    """
    c = centers_m.mean(axis=0)
    _, _, Vt = np.linalg.svd(centers_m - c)
    up = Vt[2] if float(np.mean(optical_axes @ Vt[2])) < 0 else -Vt[2]
    x = Vt[0] - (Vt[0] @ up) * up
    x /= np.linalg.norm(x)
    if (centers_m[0] - c) @ x > 0:
        x = -x
    y = np.cross(up, x)
    R_ref_world = np.stack([x, y, up], axis=1)
    T_ref_world = np.eye(4)
    T_ref_world[:3, :3] = R_ref_world
    T_ref_world[:3, 3] = c - mount_height_m * up
    T_world_ref = np.eye(4)
    T_world_ref[:3, :3] = R_ref_world.T
    T_world_ref[:3, 3] = -R_ref_world.T @ T_ref_world[:3, 3]
    return T_world_ref


def lab_scene(data_dir: Path, n_cameras: int | None = None) -> Scene:
    """The 20-camera lab of `data_dir / "bonn_lab"`, first `n_cameras` of them (all by default).

    Extrinsics (`camera_extrinsics_reference.yaml`) are poses T_cam0_camera: translation and
    quaternion [x, y, z, w] of each camera in cam_0's optical frame; the centres are coplanar to
    ~0.13 m, which is how we know they are not the inverse. The world frame comes from
    `fit_floor_frame` with the README's 2.6 m mounting height. The walkable floor is where a
    standing person (points at 0.1 m and 1.8 m) projects inside at least `LAB_MIN_VIEWS` images,
    over the bounding box of the camera centres; no furniture (map.pgm is in an unregistered
    frame).
    """
    lab_dir = data_dir / "bonn_lab"
    extr = yaml.safe_load((lab_dir / "camera_extrinsics_reference.yaml").read_text())
    intr = load_lab_intrinsics(lab_dir)
    ids = _sorted_ids(list(extr))
    T_ref_cam = []
    for cam_id in ids:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(extr[cam_id]["rotation"]).as_matrix()
        T[:3, 3] = extr[cam_id]["translation"]
        T_ref_cam.append(T)
    T_all = np.stack(T_ref_cam)
    T_world_ref = fit_floor_frame(T_all[:, :3, 3], T_all[:, :3, 2], LAB_MOUNT_HEIGHT_M)
    poses = list(T_world_ref @ T_all)
    cams_all = _make_cameras([intr[i] for i in ids], poses)
    n = len(ids) if n_cameras is None else n_cameras
    if not 1 <= n <= len(ids):
        raise ValueError(f"lab scene has {len(ids)} cameras, asked for {n}")
    cameras = {k: cams_all[k] for k in list(cams_all)[:n]}

    centers = np.stack([T[:3, 3] for T in poses])
    origin = np.floor(centers[:, :2].min(axis=0) / GRID_CELL_M) * GRID_CELL_M
    shape = tuple(np.ceil((centers[:, :2].max(axis=0) - origin) / GRID_CELL_M).astype(int) + 1)
    cx = origin[0] + GRID_CELL_M * (np.arange(shape[0]) + 0.5)
    cy = origin[1] + GRID_CELL_M * (np.arange(shape[1]) + 0.5)
    X, Y = np.meshgrid(cx, cy, indexing="ij")
    views = np.zeros(shape, dtype=np.int64)
    for cam in cams_all.values():
        ok = np.ones(shape, dtype=bool)
        for z in (0.1, 1.8):
            ok &= project_in_image(cam.model, np.stack([X, Y, np.full_like(X, z)], axis=-1))[2]
        views += ok
    free = views >= LAB_MIN_VIEWS
    return Scene("lab", cameras, np.zeros((0, 6)), (), free, origin, GRID_CELL_M, 3.2)
