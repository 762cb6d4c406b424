"""Noise-free percepts of the simulated lab's people: projections of the true joints."""

from __future__ import annotations

import time
from collections.abc import Sequence

import httpx
import numpy as np

from api.messages import Percepts, PersonPercept
from edge_client.sim import World
from server.fusion.types import Frameset, View


def perfect_percepts(world: World, camera_id: str, t_s: float, frame: int) -> Percepts:
    model = world.cameras[camera_id].model
    persons = []
    for X in world.joints_world_m(t_s)[:, :17]:
        uv = model.project(X)
        if not np.all(np.isfinite(uv)) or np.any(uv < 0) or np.any(uv >= [model.width_px, model.height_px]):
            continue
        box = [*uv.min(axis=0).tolist(), *uv.max(axis=0).tolist()]
        persons.append(PersonPercept(box_px=box, score=0.9, uv_px=uv.tolist(), confidence=[0.9] * 17,
                                     cov_px2=[[1.0, 0.0, 1.0]] * 17))
    return Percepts(frame_index=frame, capture_time_s=t_s, sent_time_s=t_s, persons=persons)


def perfect_frameset(world: World, camera_ids: Sequence[str], frame: int, rate_hz: float) -> Frameset:
    t = frame / rate_hz
    return Frameset(frame, t, {c: View(c, perfect_percepts(world, c, t, frame), t) for c in camera_ids})


def put_camera(c: httpx.Client, sid: str, body: dict, timeout_s: float = 5.0) -> httpx.Response:
    """PUT /cameras/{sid}, retrying a 404 briefly: the sensor row's commit can land just after
    POST /sensors answers (the session is torn down after the response)."""
    deadline = time.monotonic() + timeout_s
    while (r := c.put(f"/cameras/{sid}", json=body)).status_code == 404 and time.monotonic() < deadline:
        time.sleep(0.05)
    return r
