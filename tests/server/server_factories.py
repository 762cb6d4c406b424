"""Factories for server tests: valid messages and a registered sensor, made through the service layer."""

from __future__ import annotations

import numpy as np

from api.camera import Extrinsics, Intrinsics
from api.messages import Encoding, Hello, Percepts, PersonPercept
from server.fusion.types import View

INTRINSICS = Intrinsics(K=[[520.0, 0, 320.0], [0, 521.0, 240.0], [0, 0, 1]],
                        distortion=[-0.05, 0.06, 0.0002, -0.0007, -0.02], width_px=640, height_px=480)


def pose(x_m: float) -> Extrinsics:
    T = np.eye(4)
    T[:3, 3] = [x_m, 0.0, 2.5]
    return Extrinsics(T_world_camera=T.tolist())


def person(seed: int = 0) -> PersonPercept:
    rng = np.random.default_rng(seed)
    return PersonPercept(box_px=[10.0, 20.0, 300.0, 410.0], score=0.9,
                         uv_px=rng.uniform(0, 600, (17, 2)).tolist(), confidence=[0.8] * 17,
                         cov_px2=[[4.0, 0.5, 3.0]] * 17)


def percepts(frame_index: int, capture_time_s: float, n_persons: int = 1) -> Percepts:
    return Percepts(frame_index=frame_index, capture_time_s=capture_time_s, sent_time_s=capture_time_s,
                    persons=[person(i) for i in range(n_persons)])


def hello(sensor_id: str, encoding: Encoding = Encoding.json, guess_x_m: float | None = 0.0) -> Hello:
    return Hello(sensor_id=sensor_id, intrinsics=INTRINSICS, encoding=encoding,
                 extrinsics_guess=pose(guess_x_m) if guess_x_m is not None else None)


def view(sensor_id: str, capture_time_s: float, arrival_time_s: float, frame_index: int = 0) -> View:
    return View(sensor_id, percepts(frame_index, capture_time_s, n_persons=0), arrival_time_s)
