"""Small valid contract objects for the edge-client tests."""

from __future__ import annotations

import socket

from api.camera import Extrinsics, Intrinsics
from api.joints import N_COCO
from api.messages import PersonPercept

INTRINSICS = Intrinsics(K=[[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]],
                        distortion=[-0.1, 0.02, 0.001, -0.001, 0.0], width_px=640, height_px=480)
EXTRINSICS = Extrinsics(T_world_camera=[[1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 2.0],
                                        [0.0, -1.0, 0.0, 2.5], [0.0, 0.0, 0.0, 1.0]])


def person(offset_px: float = 0.0) -> PersonPercept:
    return PersonPercept(
        box_px=[100.0 + offset_px, 50.0, 200.0 + offset_px, 400.0], score=0.9,
        uv_px=[[150.0 + offset_px + j, 60.0 + 20 * j] for j in range(N_COCO)],
        confidence=[0.8] * N_COCO, cov_px2=[[4.0, 0.5, 3.0]] * N_COCO,
        depth_m=[3.0] * N_COCO, depth_sigma_m=[0.1] * N_COCO, local_track_id=3,
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
