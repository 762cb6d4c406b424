"""A simulated RGB-D sensor fills the backend's map over the real socket.

`server.main.LiveServer` on loopback and the real sensor daemon in-process with
`sim:lab-furnished?depth=1` (SimSource with its depth capability): keypoints at 10 Hz and a
semantic cloud about once a second from a worker thread. Checks: the hello announced
`semantic_cloud`, GET /api/v1/map shows occupied voxels of the lab within a few seconds, the
clouds never cost a percept, and their size on the wire.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.messages import Capability
from edge_client.daemon import Sensor, SensorSummary
from edge_client.settings import Settings as SensorSettings
from edge_client.sources.spec import SourceOptions, parse_source
from server.main import LiveServer
from server.settings import Settings as ServerSettings

ADMIN = "admin-token-for-tests-0123456789"
SENSOR = "cam_0"
MAP_TIMEOUT_S = 30.0
# Occupied needs 3 net occupied readings (ring sum > 2): a few clouds of one camera's view of the lab
# (floor, walls, a table and chairs) are needed.
MIN_OCCUPIED = 1000


async def _run_until_mapped(sensor: Sensor, base_url: str) -> tuple[dict[str, Any], SensorSummary]:
    task = asyncio.create_task(sensor.run())
    loop = asyncio.get_running_loop()
    deadline = loop.time() + MAP_TIMEOUT_S
    info: dict[str, Any] = {}
    async with httpx.AsyncClient(base_url=base_url, timeout=5.0) as client:
        while loop.time() < deadline and not task.done():
            info = (await client.get("/api/v1/map")).json()
            if info["occupied"] > MIN_OCCUPIED:
                break
            await asyncio.sleep(0.25)
    sensor.request_stop("map filled")
    return info, await task


@pytest.mark.e2e
def test_a_simulated_depth_sensor_fills_the_map_over_the_socket(tmp_path: Path) -> None:
    with LiveServer(ServerSettings(data_dir=tmp_path / "data", admin_token=ADMIN)) as live:
        r = httpx.post(f"{live.base_url}/api/v1/sensors", json={"sensor_id": SENSOR},
                       headers={"Authorization": f"Bearer {ADMIN}"})
        assert r.status_code == 201, r.text
        settings = SensorSettings(server_url=live.base_url, sensor_id=SENSOR, token=r.json()["token"],
                                  status_period_s=0.5)
        source, perception = parse_source("sim:lab-furnished?persons=2&seed=2&depth=1",
                                          SourceOptions(camera_id=SENSOR, rate_hz=10.0))
        sensor = Sensor(settings, source, perception)
        assert Capability.semantic_cloud in sensor.hello.capabilities
        info, summary = asyncio.run(_run_until_mapped(sensor, live.base_url))
        sensors = {s["sensor_id"]: s for s in httpx.get(f"{live.base_url}/api/v1/sensors").json()}
        voxels = np.frombuffer(httpx.get(f"{live.base_url}/api/v1/map/voxels").content,
                               np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("c", "u1"), ("p", "u1")]))

    assert info["occupied"] > MIN_OCCUPIED, info
    assert info["clouds_integrated"] >= 3 and info["clouds_dropped"] == 0  # messages (≤ 4096 points each)
    assert {"floor", "wall"} <= set(info["classes"]), info["classes"]
    assert "person" not in info["classes"]
    assert "semantic_cloud" in sensors[SENSOR]["capabilities"]
    # The lab's floor lies at z = 0 and its ceiling below 4 m: every voxel is inside the room.
    assert voxels["z"].min() > -0.2 and voxels["z"].max() < 4.0
    link = summary.link
    assert summary.clouds_made >= 3 and link["clouds_sent"] >= 3 and summary.cloud_errors == 0
    # Clouds are lower priority than keypoints: no percept was dropped for them.
    assert link["percepts_dropped_full"] == 0 and link["percepts_dropped_stale"] == 0
    assert summary.perception_errors == 0 and summary.frames_dropped <= 1
    assert summary.frames_perceived == summary.frames_captured - summary.frames_dropped
    bytes_per_cloud = link["cloud_bytes_up"] / link["clouds_sent"]
    assert 10_000 < bytes_per_cloud < 12 * 4096 * 16, bytes_per_cloud
