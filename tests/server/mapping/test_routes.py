"""Map REST in-process: a cloud through the hub, summary, voxel export, snapshots, prior import."""

from __future__ import annotations

import asyncio
from pathlib import Path

import httpx
import numpy as np
from server_factories import INTRINSICS, pose

from api.messages import SemanticCloud, SensorKind
from api.semantics import FLOOR, TABLE
from server.app import create_app
from server.settings import Settings
from server.store.cameras import upsert_camera
from server.store.db import session_scope
from server.store.sensors import register_sensor

LAB_MAP = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "bonn_lab" / "map.yaml"


def test_map_endpoints(server_settings: Settings) -> None:
    headers = {"Authorization": f"Bearer {server_settings.admin_token}"}

    async def main() -> None:
        app = create_app(server_settings)
        async with app.router.lifespan_context(app):
            hub = app.state.hub
            with session_scope(hub.session_factory) as s:
                register_sensor(s, "cam_0", SensorKind.static, "sensor-token-0123456789abcdef")
                upsert_camera(s, "cam_0", INTRINSICS, pose(0.0))
            hub.reload_cameras()
            g = np.arange(-500, 500, 40)
            X, Y = np.meshgrid(g, g)
            xyz = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 2000)], -1)  # a plane 2 m ahead
            cloud = SemanticCloud(frame_index=0, capture_time_s=1.0, xyz_q=xyz.tolist(),
                                  class_ids=[[TABLE, FLOOR, 0]] * len(xyz), class_prob_q=[[230, 10, 5]] * len(xyz))
            for _ in range(4):
                assert hub.on_cloud("cam_0", cloud)
            for _ in range(100):
                if hub.mapping.stats.clouds == 4:
                    break
                await asyncio.sleep(0.05)
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test/api/v1") as c:
                info = (await c.get("/map")).json()
                assert info["occupied"] == 100 and info["classes"] == {"table": info["occupied"]}
                raw = (await c.get("/map/voxels")).content
                assert len(raw) == 14 * info["occupied"]
                ply = (await c.get("/map/voxels", params={"format": "ply"})).content
                assert ply.startswith(b"ply") and f"element vertex {info['occupied']}".encode() in ply
                assert (await c.post("/map/snapshots", json={"name": "x"})).status_code == 401
                snap = await c.post("/map/snapshots", json={"name": "x"}, headers=headers)
                assert snap.status_code == 201 and snap.json()["meta"]["occupied"] == info["occupied"]
                listed = (await c.get("/map/snapshots")).json()
                assert [s["name"] for s in listed] == ["x"]
                snap_ply = await c.get(f"/map/snapshots/{snap.json()['id']}/voxels.ply")
                assert snap_ply.status_code == 200 and snap_ply.content == ply  # the snapshot is the map
                assert (await c.get("/map/snapshots/999/voxels.ply")).status_code == 404
                if LAB_MAP.is_file():
                    r = await c.post("/map/prior/floor_map", headers=headers,
                                     json={"map_yaml_path": str(LAB_MAP), "wall_height_m": 3.2, "with_floor": False})
                    assert r.status_code == 200 and r.json()["voxels"] > 10_000
                bad = await c.post("/map/prior/ply", content=b"not a ply", headers=headers)
                assert bad.status_code == 422

    asyncio.run(main())
