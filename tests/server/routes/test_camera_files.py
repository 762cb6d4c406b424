"""Camera files over REST: export one camera (JSON/YAML), import one or many as a calibration version."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import yaml
from server_factories import INTRINSICS, pose

from server.app import create_app
from server.settings import Settings

Client = httpx.AsyncClient


def run(settings: Settings, body) -> None:  # type: ignore[no-untyped-def]
    async def main() -> None:
        app = create_app(settings)
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test/api/v1") as c:
                await body(c, {"Authorization": f"Bearer {settings.admin_token}"})
    asyncio.run(main())


async def sensor_with_camera(c: Client, admin: dict[str, str], sid: str, x_m: float) -> None:
    assert (await c.post("/sensors", json={"sensor_id": sid}, headers=admin)).status_code == 201
    body = {"intrinsics": INTRINSICS.model_dump(mode="json"), "extrinsics": pose(x_m).model_dump()}
    for _ in range(50):  # the sensor row's commit can land just after the 201
        if (r := await c.put(f"/cameras/{sid}", json=body, headers=admin)).status_code != 404:
            break
        await asyncio.sleep(0.02)
    assert r.status_code == 200, r.text


def test_export_then_import_round_trips_and_creates_a_version(server_settings: Settings) -> None:
    async def body(c: Client, admin: dict[str, str]) -> None:
        await sensor_with_camera(c, admin, "cam1", 1.0)
        await sensor_with_camera(c, admin, "cam2", 2.0)
        r = await c.get("/cameras/cam1/file", params={"format": "yaml"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("application/yaml")
        doc = yaml.safe_load(r.text)
        assert doc["sensor_id"] == "cam1" and doc["intrinsics"]["K"][0][0] == 520.0
        assert np.allclose(doc["T_world_camera"], pose(1.0).T_world_camera)
        j = (await c.get("/cameras/cam2/file")).json()  # JSON by default
        assert j["sensor_id"] == "cam2"

        # two cameras in one file, cam1 moved and its lens changed
        doc["T_world_camera"] = pose(5.0).T_world_camera
        doc["intrinsics"]["K"][0][0] = 600.0
        versions_before = len((await c.get("/calibrations")).json())
        text = yaml.safe_dump({"cameras": [doc, j]})
        assert (await c.post("/cameras/import", content=text)).status_code == 401
        r = await c.post("/cameras/import", content=text, headers=admin)
        assert r.status_code == 200, r.text
        assert [i["sensor_id"] for i in r.json()] == ["cam1", "cam2"]
        versions = (await c.get("/calibrations")).json()
        assert len(versions) == versions_before + 1
        info = (await c.get("/cameras/cam1")).json()
        assert info["intrinsics"]["K"][0][0] == 600.0
        assert np.allclose(info["extrinsics"]["T_world_camera"], pose(5.0).T_world_camera)
        assert info["calibration_version"] == max(v["version"] for v in versions)
    run(server_settings, body)


def test_import_reads_an_opencv_file_and_names_bad_fields(server_settings: Settings) -> None:
    async def body(c: Client, admin: dict[str, str]) -> None:
        await sensor_with_camera(c, admin, "cam1", 1.0)
        K = [700.0, 0.0, 320.0, 0.0, 700.0, 240.0, 0.0, 0.0, 1.0]
        ocv = {"camera_matrix": {"rows": 3, "cols": 3, "data": K}, "distortion_coefficients": [0.1, 0, 0, 0, 0],
               "image_width": 640, "image_height": 480}
        r = await c.post("/cameras/import", content=json.dumps(ocv), headers=admin)
        assert r.status_code == 422 and "sensor_id" in r.json()["detail"]  # no id in the file or the query
        versions_before = len((await c.get("/calibrations")).json())
        r = await c.post("/cameras/import", params={"sensor_id": "cam1"}, content=json.dumps(ocv),
                         headers={**admin, "Content-Type": "application/json"})
        assert r.status_code == 200, r.text
        assert r.json()[0]["intrinsics"]["K"][0][0] == 700.0
        assert len((await c.get("/calibrations")).json()) == versions_before  # no pose: no new version

        bad = {"cameras": [{"sensor_id": "cam1", "intrinsics": {"K": [[1, 0], [0, 1]], "width_px": 640,
                                                                 "height_px": 480}}]}
        r = await c.post("/cameras/import", content=json.dumps(bad), headers=admin)
        assert r.status_code == 422 and "cameras[0] (cam1)" in r.json()["detail"]
        assert "intrinsics.K" in r.json()["detail"]
        ghost = {"cameras": {"nobody": {"intrinsics": INTRINSICS.model_dump(mode="json")}}}
        r = await c.post("/cameras/import", content=json.dumps(ghost), headers=admin)
        assert r.status_code == 404 and "nobody" in r.json()["detail"]
        odd = {"cameras": {"a/b" + "x" * 300: {"intrinsics": INTRINSICS.model_dump(mode="json")}}}
        r = await c.post("/cameras/import", content=json.dumps(odd), headers=admin)  # no file name: still read
        assert r.status_code == 404 and "a/b" in r.json()["detail"]
        assert (await c.get("/cameras/nobody/file")).status_code == 404
    run(server_settings, body)
