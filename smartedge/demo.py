"""`smartedge demo`: the backend, its 3D view and simulated sensors, all on this machine.

The demo keeps its tokens in `<data-dir>/demo-tokens.json` so a second run reuses the same store
(cameras, calibrations) and the same sensor registrations.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import sys
import time
from pathlib import Path

import httpx

from smartedge.orchestrate import API, ProcessGroup, register_sensor, smartedge_command, start_server


def _tokens(data_dir: Path, sensor_ids: list[str]) -> dict[str, object]:
    path = data_dir / "demo-tokens.json"
    stored: dict[str, object] = json.loads(path.read_text()) if path.exists() else {}
    sensors = dict(stored.get("sensors", {}))  # type: ignore[call-overload]
    for sid in sensor_ids:
        sensors.setdefault(sid, secrets.token_urlsafe(24))
    out = {"admin_token": stored.get("admin_token") or secrets.token_urlsafe(32), "sensors": sensors}
    data_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(out, f, indent=1)
    return out


def _status_line(base_url: str, admin_token: str) -> str:
    try:
        sensors = httpx.get(f"{base_url}{API}/sensors", timeout=2.0,
                            headers={"Authorization": f"Bearer {admin_token}"}).json()
        scene = httpx.get(f"{base_url}{API}/scene", timeout=2.0).json()
    except (httpx.HTTPError, ValueError) as e:
        return f"backend not answering: {e}"
    live = [s for s in sensors if s.get("connected")]
    fps = sum(s.get("percepts_per_s", 0.0) for s in live) / max(1, len(live))
    fusion = scene.get("fusion_ms")
    return (f"sensors live {len(live)}/{len(sensors)} · {fps:.1f} fps each · persons {len(scene['persons'])}"
            f" · fusion {fusion:.1f} ms" if fusion is not None else
            f"sensors live {len(live)}/{len(sensors)} · {fps:.1f} fps each · persons {len(scene['persons'])}")


def run_demo(args: argparse.Namespace) -> int:
    from edge_client.sim.world import World

    if not 1 <= args.sensors <= 16:
        print("--sensors must be between 1 and 16", file=sys.stderr)
        return 2
    data_dir = Path(args.data_dir)
    world = World(args.scene, args.persons, args.seed, n_cameras=args.sensors)
    camera_ids = sorted(world.cameras, key=lambda c: int(c.split("_")[-1]))[: args.sensors]
    tokens = _tokens(data_dir, camera_ids)
    admin_token = str(os.environ.get("SMARTEDGE_ADMIN_TOKEN") or tokens["admin_token"])
    sensor_tokens: dict[str, str] = tokens["sensors"]  # type: ignore[assignment]
    # Every sensor process must simulate the same world: share one epoch, aligned to the frame grid.
    epoch_s = math.floor(time.time())

    with ProcessGroup(data_dir / "logs") as group:
        if args.attach:
            base_url = args.attach.rstrip("/")
        else:
            print(f"starting the backend (store and logs in {data_dir}/) …", flush=True)
            base_url = start_server(group, port=args.port, data_dir=data_dir, admin_token=admin_token,
                                    pipeline="fusion", dashboard_port=args.viewer_port)
        cam_dir = data_dir / "cameras"
        cam_dir.mkdir(parents=True, exist_ok=True)
        for cid in camera_ids:
            register_sensor(base_url, admin_token, cid, sensor_tokens[cid])
            cam_file = cam_dir / f"{cid}.json"
            cam_file.write_text(json.dumps(world.camera_file_dict(cid), indent=1))
            source = f"sim:{args.scene}?persons={args.persons}&seed={args.seed}&cameras={args.sensors}"
            group.start(f"sensor-{cid}", smartedge_command(
                "sensor", "--server", base_url, "--id", cid, "--source", source, "--camera", str(cam_file),
                "--rate", str(args.rate), "--sim-epoch", str(epoch_s)),
                env={"SMARTEDGE_SENSOR_TOKEN": sensor_tokens[cid]})
        host = base_url.split("://", 1)[1].rsplit(":", 1)[0]
        print(f"console: {base_url}/", flush=True)
        if not args.attach:
            print(f"3d view: http://{host}:{args.viewer_port}/", flush=True)
        print(f"api docs: {base_url}/docs · admin token in {data_dir}/demo-tokens.json · Ctrl-C stops",
              flush=True)
        started = time.monotonic()
        while args.duration is None or time.monotonic() - started < args.duration:
            time.sleep(min(5.0, args.duration or 5.0))
            failed = group.failed()
            if failed:
                for name in failed:
                    print(f"{name} exited:\n{group.tail(name)}", file=sys.stderr)
                return 1
            print(_status_line(base_url, admin_token), flush=True)
    return 0
