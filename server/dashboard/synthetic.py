"""A small synthetic scene (cameras on a ring, standing persons) for dashboard tests and by-hand checks.

Independent of the simulator on purpose: the dashboard's tests need exact, hand-checkable geometry.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel, Intrinsics
from api.rest import Person3D, SceneState

# A standing adult in a body frame (x left, y forward, z up; metres), body-model joint order.
STANDING_BODY_M: Final = np.array([
    (0.00, 0.10, 1.60),  # nose
    (0.03, 0.08, 1.64), (-0.03, 0.08, 1.64),  # eyes
    (0.07, 0.02, 1.62), (-0.07, 0.02, 1.62),  # ears
    (0.18, 0.00, 1.42), (-0.18, 0.00, 1.42),  # shoulders
    (0.22, 0.02, 1.14), (-0.22, 0.02, 1.14),  # elbows
    (0.24, 0.06, 0.88), (-0.24, 0.06, 0.88),  # wrists
    (0.10, 0.00, 0.95), (-0.10, 0.00, 0.95),  # hips
    (0.11, 0.02, 0.50), (-0.11, 0.02, 0.50),  # knees
    (0.11, 0.00, 0.08), (-0.11, 0.00, 0.08),  # ankles
    (0.00, 0.00, 1.42),  # neck
    (0.00, 0.00, 0.95),  # pelvis
], dtype=np.float64)

SYNTHETIC_INTRINSICS: Final = Intrinsics(
    K=[[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]], width_px=1280, height_px=720
)


def look_at_T_world_camera(
    center_world_m: NDArray[np.float64], target_world_m: NDArray[np.float64]
) -> NDArray[np.float64]:
    """T_world_camera (4, 4) of an OpenCV camera at `center_world_m` looking at `target_world_m`, z up."""
    forward = target_world_m - center_world_m
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward], axis=1)
    T[:3, 3] = center_world_m
    return T


def ring_cameras(n: int, radius_m: float = 4.0, height_m: float = 2.5) -> dict[str, CameraModel]:
    """`n` cameras `cam0..` evenly on a ring around the origin, all looking at (0, 0, 1)."""
    cameras = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        center = np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m])
        T = look_at_T_world_camera(center, np.array([0.0, 0.0, 1.0]))
        cameras[f"cam{i}"] = CameraModel(SYNTHETIC_INTRINSICS, T)
    return cameras


def person_at(track_id: int, x_m: float, y_m: float, yaw_rad: float = 0.0) -> Person3D:
    """The standing body turned by `yaw_rad` about z and placed with its pelvis above (x_m, y_m)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    xyz = STANDING_BODY_M @ R.T + (x_m, y_m, 0.0)
    return Person3D(track_id=track_id, joints_xyz_m=xyz.tolist())


def walking_scene(frameset_id: int, time_s: float, track_ids: tuple[int, ...] = (1, 2)) -> SceneState:
    """Persons walking on circles of different radii at 0.5 rad/s; deterministic in `time_s`."""
    persons = []
    for k, track_id in enumerate(track_ids):
        r = 1.0 + 0.8 * k
        a = 0.5 * time_s + 2.0 * k
        persons.append(person_at(track_id, r * np.cos(a), r * np.sin(a), a + np.pi))
    return SceneState(frameset_id=frameset_id, capture_time_s=time_s, fusion_ms=1.5, persons=persons)
