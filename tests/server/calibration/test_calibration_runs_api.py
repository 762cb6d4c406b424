"""End to end: a real server, percepts over REST, a run over REST and its WebSocket, apply, rollback,
restart."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np
import websockets
from shared_data import lab_world
from synthetic import perfect_percepts, put_camera

from api.camera import Extrinsics
from api.codec import encode
from api.messages import Encoding
from server.main import LiveServer
from server.settings import Settings
from smartedge.bench.calib import perturb

RATE_HZ = 10.0
# The lab cameras that see the simulated people most (fewer sockets, same geometry).
CAMERAS = ("cam_8", "cam_19", "cam_15", "cam_3", "cam_13", "cam_9", "cam_14", "cam_11")
T0_S = 1000.0


def _admin(settings: Settings) -> dict[str, str]:
    return {"Authorization": f"Bearer {settings.admin_token}"}


def test_run_lifecycle_apply_rollback_and_restart(server_settings: Settings) -> None:
    # Views of one frame arrive one POST after another: let a frameset wait for all of them.
    server_settings = server_settings.model_copy(update={"frameset_max_wait_s": 2.0, "frameset_window_s": 0.05})
    world = lab_world(2, 3)
    ids = list(CAMERAS)
    T_guess = perturb({c: world.cameras[c].T_world_camera for c in ids}, ids[0], 0.05, 2.0,
                      np.random.default_rng(0))
    admin = _admin(server_settings)
    with LiveServer(server_settings) as server, httpx.Client(base_url=server.base_url + "/api/v1") as c:
        tokens = {}
        for sid in ids:
            created = c.post("/sensors", json={"sensor_id": sid}, headers=admin)
            assert created.status_code == 201
            tokens[sid] = created.json()["token"]
            body = {"intrinsics": world.cameras[sid].intrinsics.model_dump(),
                    "extrinsics": Extrinsics.from_matrix(T_guess[sid]).model_dump()}
            with httpx.Client(base_url=server.base_url + "/api/v1", headers=admin) as ac:
                assert put_camera(ac, sid, body).status_code == 200
        guess_version = c.get("/calibrations").json()[-1]["version"]
        assert c.post("/calibration/runs", json={}, headers={}).status_code == 401
        r = c.post("/calibration/runs", json={"duration_s": 600, "auto_stop": False}, headers=admin)
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        assert c.post("/calibration/runs", json={}, headers=admin).status_code == 409  # one at a time
        assert c.post(f"/calibration/runs/{run_id}/apply", headers=admin).status_code == 409  # no cycle yet

        async def first_progress() -> dict:
            async with websockets.connect(f"{server.ws_url}/api/v1/calibration/runs/{run_id}/progress") as ws:
                return json.loads(await asyncio.wait_for(ws.recv(), 5.0))

        assert asyncio.run(first_progress())["run_id"] == run_id
        state: dict = {}
        for f in range(80):
            t = T0_S + f / RATE_HZ
            for sid in ids:
                c.post(f"/sensors/{sid}/percepts", content=encode(perfect_percepts(world, sid, t, f), Encoding.json),
                       headers={"Authorization": f"Bearer {tokens[sid]}", "Content-Type": "application/json"})
            if f % 10 == 9:
                state = c.get(f"/calibration/runs/{run_id}").json()
                if state["cycles"] >= 3:
                    break
        deadline = time.monotonic() + 20
        while state["cycles"] < 3 and time.monotonic() < deadline:
            time.sleep(0.2)
            state = c.get(f"/calibration/runs/{run_id}").json()
        assert state["cycles"] >= 3, {k: v for k, v in state.items() if k != "cameras"}
        assert state["framesets_used"] > 0 and state["hypotheses_used"] > 0
        assert state["status"] == "running"
        applied = c.post(f"/calibration/runs/{run_id}/apply", headers=admin)
        assert applied.status_code == 200, applied.text
        version = applied.json()["version"]
        assert version > guess_version and applied.json()["source"] == "calibration_run"
        assert c.get(f"/calibration/runs/{run_id}").json()["status"] == "applied"
        active = [v for v in c.get("/calibrations").json() if v["active"]]
        assert [v["version"] for v in active] == [version]
        constrained = [cam["sensor_id"] for cam in state["cameras"]
                       if cam["constrained"] and cam["sensor_id"] != state["reference_camera"]]
        assert constrained
        moved = constrained[-1]
        cam_now = c.get(f"/cameras/{moved}").json()
        assert cam_now["calibration_version"] == version
        assert not np.allclose(cam_now["extrinsics"]["T_world_camera"], T_guess[moved], atol=1e-6)
        hub_T = server._server.config.app.state.hub.cameras[moved].T_world_camera  # fusion uses it
        np.testing.assert_allclose(hub_T, cam_now["extrinsics"]["T_world_camera"], atol=1e-9)
        # rollback to the guess version
        assert c.post(f"/calibrations/{guess_version}/activate", headers=admin).status_code == 200
        np.testing.assert_allclose(server._server.config.app.state.hub.cameras[moved].T_world_camera,
                                   T_guess[moved], atol=1e-9)
        assert c.post(f"/calibrations/{version}/activate", headers=admin).status_code == 200
    with LiveServer(server_settings) as server, httpx.Client(base_url=server.base_url + "/api/v1") as c:
        assert c.get(f"/cameras/{moved}").json()["calibration_version"] == version  # survives a restart
        runs = c.get("/calibration/runs").json()  # and so does the run, applied, with its result
        assert [(r["run_id"], r["status"], r["applied_version"]) for r in runs] == [(run_id, "applied", version)]
        assert runs[0]["cycles"] >= state["cycles"] >= 3
        assert c.post(f"/calibration/runs/{run_id}/apply", headers=admin).status_code == 409  # applied once


def test_server_shutdown_ends_the_run_child_process(server_settings: Settings) -> None:
    world = lab_world(2, 3)
    admin = _admin(server_settings)
    with LiveServer(server_settings) as server, httpx.Client(base_url=server.base_url + "/api/v1") as c:
        for sid in CAMERAS[:2]:
            assert c.post("/sensors", json={"sensor_id": sid}, headers=admin).status_code == 201
            body = {"intrinsics": world.cameras[sid].intrinsics.model_dump(),
                    "extrinsics": Extrinsics.from_matrix(world.cameras[sid].T_world_camera).model_dump()}
            with httpx.Client(base_url=server.base_url + "/api/v1", headers=admin) as ac:
                assert put_camera(ac, sid, body).status_code == 200
        r = c.post("/calibration/runs", json={"duration_s": 600, "auto_stop": False}, headers=admin)
        assert r.status_code == 201, r.text
        run = server._server.config.app.state.calibration_runs.get(r.json()["run_id"])
        deadline = time.monotonic() + 60
        while run.child_pid is None and time.monotonic() < deadline:  # the child has started
            time.sleep(0.05)
        assert run.child_pid is not None and run._child.is_alive()
    assert not run._child.is_alive()  # the server's shutdown ended it
    assert run.status == "stopped" and "shut down" in (run.error or "")
    with LiveServer(server_settings) as server, httpx.Client(base_url=server.base_url + "/api/v1") as c:
        # after a restart: the run is kept, failed (it never had its end solve), and ids go on
        runs = c.get("/calibration/runs").json()
        assert [(r["run_id"], r["status"]) for r in runs] == [(run.run_id, "failed")]
        assert "shut down" in runs[0]["error"]
        assert c.post(f"/calibration/runs/{run.run_id}/apply", headers=admin).status_code == 409
        r = c.post("/calibration/runs", json={"duration_s": 600, "auto_stop": False}, headers=admin)
        assert r.status_code == 201 and r.json()["run_id"] == run.run_id + 1
