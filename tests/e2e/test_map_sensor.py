"""A simulated RGB-D sensor fills the backend's map over the real socket.

`server.main.LiveServer` on loopback and the real sensor daemon in-process with
`sim:lab-furnished?depth=1` (SimSource with its depth capability): keypoints at 10 Hz and a
semantic cloud about once a second from a worker thread. Checks: the hello announced
`semantic_cloud`, GET /api/v1/map shows occupied voxels of the lab, the clouds never cost a
percept on the link, the sensor kept perceiving, and the clouds' size on the wire.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from shared_data import needs_lab

from api.messages import Capability
from edge_client.daemon import Sensor, SensorSummary
from edge_client.settings import Settings as SensorSettings
from edge_client.sources.spec import SourceOptions, parse_source
from server.main import LiveServer
from server.settings import Settings as ServerSettings

ADMIN = "admin-token-for-tests-0123456789"
SENSOR = "cam_0"
# Polled, so it costs nothing when the map fills quickly (~5 s idle); at load 13 on 2 cores it took 24 s.
MAP_TIMEOUT_S = 120.0
# Occupied needs 3 net occupied readings (ring sum > 2): a few clouds of one camera's view of the lab
# (floor, walls, a table and chairs) are needed.
MIN_OCCUPIED = 1000


async def _run_until_mapped(sensor: Sensor, base_url: str) -> tuple[dict[str, Any], SensorSummary]:
    task = asyncio.create_task(sensor.run())
    loop = asyncio.get_running_loop()
    deadline = loop.time() + MAP_TIMEOUT_S
    info: dict[str, Any] = {}
    # A lost response, not a slow one: at 5 s a poll timed out on 2 cores shared with a benchmark.
    async with httpx.AsyncClient(base_url=base_url, timeout=30.0) as client:
        while loop.time() < deadline and not task.done():
            info = (await client.get("/api/v1/map")).json()
            if info["occupied"] > MIN_OCCUPIED:
                break
            await asyncio.sleep(0.25)
    sensor.request_stop("map filled")
    return info, await task


@pytest.mark.e2e
@needs_lab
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
    # Messages of ≤ 4096 points each. The mapper drops the oldest waiting ones when it falls behind
    # (tests/server/mapping/test_service_queue.py): none on an idle machine, 9 of 24 beside a two-process
    # benchmark and the test suite on 2 cores; those integrated still fill the map, as checked above.
    assert info["clouds_integrated"] >= 3
    assert {"floor", "wall"} <= set(info["classes"]), info["classes"]
    assert "person" not in info["classes"]
    assert "semantic_cloud" in sensors[SENSOR]["capabilities"]
    # The lab's floor lies at z = 0 and its ceiling below 4 m: every voxel is inside the room.
    assert voxels["z"].min() > -0.2 and voxels["z"].max() < 4.0
    link = summary.link
    # Clouds yield to percepts (dropped while percepts wait or when stale): under load few are sent
    # whole (2 of 7 made at load 17), yet their messages fill the map, as checked above.
    assert link["clouds_sent"] >= 1 and summary.clouds_made >= link["clouds_sent"]
    assert summary.cloud_errors == 0
    # Clouds are lower priority than keypoints: no percept was dropped for them.
    assert link["percepts_dropped_full"] == 0 and link["percepts_dropped_stale"] == 0
    assert summary.perception_errors == 0
    assert summary.frames_perceived == summary.frames_captured - summary.frames_dropped
    # Frames dropped (newest wins, tests/edge_client/test_sensor_daemon.py) measure the CPU share the
    # sensor got, not the clouds: 0-1 on an idle machine, 14 at load 16, 65 of 244 at load 13 and
    # 187 of 303 at load 17 on 2 cores. So only: the sensor kept perceiving while clouds were made.
    assert summary.frames_perceived >= 10, summary
    bytes_per_cloud = link["cloud_bytes_up"] / link["clouds_sent"]
    assert 10_000 < bytes_per_cloud < 12 * 4096 * 16, bytes_per_cloud
