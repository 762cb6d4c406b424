"""REST API in-process over the ASGI transport (lifespan run by hand: migrate, hub, worker)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

import httpx
from server_factories import INTRINSICS, percepts, pose

from api.codec import encode
from api.messages import Encoding
from server.app import create_app
from server.settings import Settings
from server.store.cameras import upsert_camera
from server.store.db import session_scope

Client = httpx.AsyncClient


@asynccontextmanager
async def client(settings: Settings) -> AsyncIterator[tuple[Client, object]]:
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test/api/v1") as c:
            yield c, app


def run(settings: Settings, body: Callable[[Client, object], Awaitable[None]]) -> None:
    async def main() -> None:
        async with client(settings) as (c, app):
            await body(c, app)
    asyncio.run(main())


def admin(settings: Settings) -> dict[str, str]:
    return {"Authorization": f"Bearer {settings.admin_token}"}


async def create_sensor(c: Client, settings: Settings, sensor_id: str) -> str:
    r = await c.post("/sensors", json={"sensor_id": sensor_id}, headers=admin(settings))
    assert r.status_code == 201, r.text
    return r.json()["token"]


def test_health_and_openapi(server_settings: Settings) -> None:
    async def body(c: Client, app: object) -> None:
        h = (await c.get("/health")).json()
        assert h["status"] == "ok" and h["database"] == "sqlite" and h["sensors_connected"] == 0
        paths = (await c.get("http://test/openapi.json")).json()["paths"]
        assert {"/api/v1/sensors", "/api/v1/cameras/{sensor_id}", "/api/v1/scene",
                "/api/v1/calibrations/{version}/activate",
                "/api/v1/sensors/{sensor_id}/percepts"} <= set(paths)
        assert (await c.get("http://test/docs")).status_code == 200
    run(server_settings, body)


def test_admin_routes_refuse_missing_and_wrong_tokens(server_settings: Settings) -> None:
    async def body(c: Client, app: object) -> None:
        r = await c.post("/sensors", json={"sensor_id": "cam1"})
        assert r.status_code == 401 and r.json()["detail"] == "admin token required"
        r = await c.post("/sensors", json={"sensor_id": "cam1"}, headers={"Authorization": "Bearer nope"})
        assert r.status_code == 403
        token = await create_sensor(c, server_settings, "cam1")
        sensor = {"Authorization": f"Bearer {token}"}  # a sensor token is not an admin token
        assert (await c.post("/sensors", json={"sensor_id": "x"}, headers=sensor)).status_code == 403
        put = {"extrinsics": pose(1.0).model_dump()}
        assert (await c.put("/cameras/cam1", json=put)).status_code == 401
        assert (await c.put("/cameras/cam1", json=put, headers=sensor)).status_code == 403
        assert (await c.post("/calibrations/1/activate", headers=sensor)).status_code == 403
        assert (await c.get("/calibrations")).json() == []  # nothing changed
    run(server_settings, body)


def test_create_sensor_shows_token_once_and_refuses_duplicates(server_settings: Settings) -> None:
    async def body(c: Client, app: object) -> None:
        token = await create_sensor(c, server_settings, "cam1")
        assert len(token) >= 40
        chosen = {"sensor_id": "cam2", "kind": "robot", "token": "chosen-token-0123456789"}
        r = await c.post("/sensors", json=chosen, headers=admin(server_settings))
        assert r.json() == {"sensor_id": "cam2", "token": "chosen-token-0123456789"}
        r = await c.post("/sensors", json={"sensor_id": "cam1"}, headers=admin(server_settings))
        assert r.status_code == 409
        r = await c.post("/sensors", json={"sensor_id": "bad id!"}, headers=admin(server_settings))
        assert r.status_code == 422
        listed = (await c.get("/sensors")).json()
        assert [(s["sensor_id"], s["kind"], s["connected"]) for s in listed] == \
            [("cam1", "static", False), ("cam2", "robot", False)]
        assert "token" not in listed[0]
    run(server_settings, body)


def test_camera_put_makes_calibration_versions_and_activation_rolls_back(server_settings: Settings) -> None:
    async def body(c: Client, app: object) -> None:
        await create_sensor(c, server_settings, "cam1")
        r = await c.get("/cameras/cam1")
        assert r.status_code == 404 and "unknown camera" in r.json()["detail"]
        assert (await c.put("/cameras/ghost", json={}, headers=admin(server_settings))).status_code == 404
        put = {"intrinsics": INTRINSICS.model_dump(), "extrinsics": pose(1.0).model_dump()}
        r = await c.put("/cameras/cam1", json=put, headers=admin(server_settings))
        assert r.status_code == 200 and r.json()["calibration_version"] == 1
        r = await c.put("/cameras/cam1", json={"extrinsics": pose(2.0).model_dump()},
                        headers=admin(server_settings))
        assert r.json()["calibration_version"] == 2
        hub = app.state.hub  # type: ignore[attr-defined]
        assert math.isclose(hub.cameras["cam1"].center_world_m[0], 2.0)
        versions = (await c.get("/calibrations")).json()
        assert [(v["version"], v["active"], v["source"]) for v in versions] == \
            [(1, False, "manual"), (2, True, "manual")]
        r = await c.post("/calibrations/1/activate", headers=admin(server_settings))
        assert r.status_code == 200 and r.json()["active"]
        assert math.isclose(hub.cameras["cam1"].center_world_m[0], 1.0)  # switched without restart
        cam = (await c.get("/cameras/cam1")).json()
        assert cam["calibration_version"] == 1 and cam["extrinsics"]["T_world_camera"][0][3] == 1.0
        assert [x["sensor_id"] for x in (await c.get("/cameras")).json()] == ["cam1"]
        assert (await c.post("/calibrations/99/activate", headers=admin(server_settings))).status_code == 404
        bad = {"extrinsics": {"T_world_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}
        assert (await c.put("/cameras/cam1", json=bad, headers=admin(server_settings))).status_code == 422
    run(server_settings, body)


def test_rest_percepts_auth_validation_and_both_encodings(server_settings: Settings) -> None:
    async def body(c: Client, app: object) -> None:
        t1 = await create_sensor(c, server_settings, "cam1")
        t2 = await create_sensor(c, server_settings, "cam2")
        with session_scope(app.state.session_factory) as s:  # type: ignore[attr-defined]
            upsert_camera(s, "cam1", INTRINSICS, pose(0.0))
        p = percepts(0, 100.0, n_persons=2)
        js = encode(p, Encoding.json)
        url = "/sensors/cam1/percepts"
        assert (await c.post(url, content=js)).status_code == 401
        assert (await c.post(url, content=js, headers={"Authorization": f"Bearer {t2}"})).status_code == 403
        assert (await c.post("/sensors/ghost/percepts", content=js,
                             headers={"Authorization": f"Bearer {t1}"})).status_code == 404
        auth = {"Authorization": f"Bearer {t1}"}
        r = await c.post(url, content=js, headers={**auth, "Content-Type": "application/json"})
        assert r.status_code == 200 and r.json()["accepted"] and r.json()["frameset_id"] == 0
        packed = encode(percepts(1, 100.1), Encoding.msgpack)
        r = await c.post(url, content=packed, headers={**auth, "Content-Type": "application/msgpack"})
        assert r.json() == {"accepted": True, "frameset_id": 1}
        bad = p.model_dump(mode="json")
        bad["frame_index"] = 2
        bad["persons"][1]["uv_px"] = bad["persons"][1]["uv_px"][:5]
        r = await c.post(url, json=bad, headers=auth)
        assert r.status_code == 422 and "persons.1.uv_px" in r.json()["detail"]
        r = await c.post(url, content=b"\xc1garbage", headers={**auth, "Content-Type": "application/msgpack"})
        assert r.status_code == 400
        r = await c.post(url, content=b"x" * (server_settings.max_message_bytes + 1), headers=auth)
        assert r.status_code == 413
        status = encode(percepts(3, 100.2), Encoding.json).replace('"percepts"', '"status"', 1)
        assert (await c.post(url, content=status, headers=auth)).status_code == 422
        info = {s["sensor_id"]: s for s in (await c.get("/sensors")).json()}
        assert info["cam1"]["percepts_total"] == 2 and info["cam1"]["errors_total"] == 4
        assert info["cam1"]["persons_per_s"] > 0 and info["cam1"]["last_capture_time_s"] == 100.1
        assert info["cam2"]["errors_total"] == 0
        for _ in range(200):  # the worker thread fuses the framesets
            scene = (await c.get("/scene")).json()
            if scene["frameset_id"] == 1:
                break
            await asyncio.sleep(0.01)
        assert scene["frameset_id"] == 1 and scene["sensors_in_frameset"] == ["cam1"]
        assert scene["fusion_ms"] is not None
    run(server_settings, body)
