"""The real loop: `smartedge server` and two `smartedge sensor` processes over loopback.

Percepts go up, feedback comes down to both sensors, the backend fuses the simulated people, and a
server restart loses neither the registrations, the cameras nor the sensors (they reconnect).
"""

from __future__ import annotations

import json
import math
import secrets
import time
from pathlib import Path

import httpx
import pytest

from edge_client.sim.world import World
from smartedge.orchestrate import (
    API,
    ProcessGroup,
    free_port,
    register_sensor,
    smartedge_command,
    start_server,
)

pytestmark = pytest.mark.e2e
SENSORS = ("cam_0", "cam_1", "cam_2")


def _start_sensors(group: ProcessGroup, base_url: str, tmp: Path, tokens: dict[str, str], epoch_s: int) -> None:
    world = World("room", 2, seed=3, n_cameras=len(SENSORS))
    for cid in SENSORS:
        cam = tmp / f"{cid}.json"
        cam.write_text(json.dumps(world.camera_file_dict(cid)))
        group.start(f"sensor-{cid}", smartedge_command(
            "sensor", "--server", base_url, "--id", cid, "--camera", str(cam), "--rate", "15",
            "--source", f"sim:room?persons=2&seed=3&cameras={len(SENSORS)}", "--sim-epoch", str(epoch_s),
            "--feedback-log", str(tmp / f"{cid}.fb.jsonl"), "--duration", "40"),
            env={"SMARTEDGE_SENSOR_TOKEN": tokens[cid]})


def _wait(predicate, timeout_s: float, what: str) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what}")


def _sensors(base_url: str, admin: str) -> dict[str, dict]:
    rows = httpx.get(f"{base_url}{API}/sensors", headers={"Authorization": f"Bearer {admin}"}, timeout=5).json()
    return {r["sensor_id"]: r for r in rows}


def _feedback_lines(tmp: Path, cid: str) -> int:
    path = tmp / f"{cid}.fb.jsonl"
    return len(path.read_text().splitlines()) if path.exists() else 0


def test_server_and_sensor_processes_close_the_loop_and_survive_a_restart(tmp_path: Path) -> None:
    admin = secrets.token_urlsafe(32)
    tokens = {cid: secrets.token_urlsafe(24) for cid in SENSORS}
    port = free_port()
    data_dir = tmp_path / "server"
    with ProcessGroup(tmp_path / "logs") as group:
        base_url = start_server(group, port=port, data_dir=data_dir, admin_token=admin, publish_after=3)
        for cid in SENSORS:
            register_sensor(base_url, admin, cid, tokens[cid])
        _start_sensors(group, base_url, tmp_path, tokens, math.floor(time.time()))

        _wait(lambda: all(s["connected"] for s in _sensors(base_url, admin).values()), 30, "sensors to connect")
        _wait(lambda: all(_feedback_lines(tmp_path, c) > 20 for c in SENSORS), 30, "feedback at every sensor")
        _wait(lambda: len(httpx.get(f"{base_url}{API}/scene", timeout=5).json()["persons"]) == 2, 30,
              "the two simulated people in the fused scene")
        cameras = httpx.get(f"{base_url}{API}/cameras", timeout=5).json()
        assert {c["sensor_id"] for c in cameras} == set(SENSORS)

        # Restart the backend on the same port and data dir: the sensors keep running and reconnect.
        group.stop("server")
        before = {c: _feedback_lines(tmp_path, c) for c in SENSORS}
        time.sleep(1.0)
        assert all(group.procs[f"sensor-{c}"].poll() is None for c in SENSORS), "a sensor died with the server"
        base_url = start_server(group, port=port, data_dir=data_dir, admin_token=admin, publish_after=3)
        _wait(lambda: all(s["connected"] for s in _sensors(base_url, admin).values()), 30, "reconnection")
        _wait(lambda: all(_feedback_lines(tmp_path, c) > before[c] + 10 for c in SENSORS), 30,
              "feedback after the restart")
        assert set(_sensors(base_url, admin)) == set(SENSORS)
        assert {c["sensor_id"] for c in httpx.get(f"{base_url}{API}/cameras", timeout=5).json()} == set(SENSORS)
        # The sensors' own round-trip figures are sane (capture → feedback arrival).
        rtts = [json.loads(line)["round_trip_ms"] for c in SENSORS
                for line in (tmp_path / f"{c}.fb.jsonl").read_text().splitlines()]
        assert 0 < sorted(rtts)[len(rtts) // 2] < 1000
