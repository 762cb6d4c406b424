"""Which cameras a calibration run takes, and from which initial pose."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from server_factories import INTRINSICS, pose

from api.rest import CameraInfo
from server.app import create_app
from server.calibration.run import run_cameras
from server.settings import Settings


def info(sid: str, x_m: float | None, intrinsics: bool = True) -> CameraInfo:
    return CameraInfo(sensor_id=sid, intrinsics=INTRINSICS if intrinsics else None,
                      extrinsics=None if x_m is None else pose(x_m))


def test_the_active_pose_unless_one_is_supplied_and_a_poseless_camera_joins_with_one() -> None:
    infos = [info("a", 0.0), info("b", 1.0), info("c", None), info("d", None), info("e", 2.0, intrinsics=False)]
    cameras, initial = run_cameras(infos, {"b": pose(1.5), "c": pose(3.0)})
    assert sorted(cameras) == ["a", "b", "c"]  # d: no pose at all; e: no intrinsics
    assert initial["a"][0, 3] == 0.0 and initial["b"][0, 3] == 1.5 and initial["c"][0, 3] == 3.0
    np.testing.assert_array_equal(cameras["c"].T_world_camera, initial["c"])


@pytest.mark.parametrize(("supplied", "message"), [
    ({"x": pose(0.0)}, "'x' is not a registered camera"),
    ({"e": pose(0.0)}, "camera 'e' has no intrinsics yet"),
])
def test_a_supplied_pose_for_a_camera_that_cannot_take_it(supplied: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        run_cameras([info("a", 0.0), info("b", 1.0), info("e", 2.0, intrinsics=False)], supplied)


def test_too_few_cameras_names_the_ones_left_out() -> None:
    with pytest.raises(ValueError, match=r"got 1; without intrinsics: \['e'\]; without any pose .*: \['d'\]"):
        run_cameras([info("a", 0.0), info("d", None), info("e", 2.0, intrinsics=False)], None)


def test_start_refuses_with_the_reason(server_settings: Settings) -> None:
    async def main() -> None:
        app = create_app(server_settings)
        admin = {"Authorization": f"Bearer {server_settings.admin_token}"}
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test/api/v1", headers=admin) as c:
                for sid, body in (("a", {"intrinsics": INTRINSICS.model_dump(mode="json"),
                                         "extrinsics": pose(0.0).model_dump()}),
                                  ("d", {"intrinsics": INTRINSICS.model_dump(mode="json")})):
                    assert (await c.post("/sensors", json={"sensor_id": sid})).status_code == 201
                    for _ in range(50):  # the sensor row's commit can land just after the 201
                        if (r := await c.put(f"/cameras/{sid}", json=body)).status_code != 404:
                            break
                        await asyncio.sleep(0.02)
                    assert r.status_code == 200, r.text
                r = await c.post("/calibration/runs", json={})
                assert r.status_code == 422 and "without any pose (give one in initial_extrinsics): ['d']" in r.text
                r = await c.post("/calibration/runs", json={"initial_extrinsics": {"nobody": pose(0.0).model_dump()}})
                assert r.status_code == 422 and "'nobody' is not a registered camera" in r.text
                assert (await c.get("/calibration/runs")).json() == []
    asyncio.run(main())
