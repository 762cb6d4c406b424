from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from api.camera import Extrinsics, Intrinsics
from server.main import LiveServer
from server.settings import Settings
from smartedge.cli import build_parser

ADMIN = "admin-token-for-tests-0123456789"
INTRINSICS = Intrinsics(K=[[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]], width_px=640, height_px=480)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data", admin_token=ADMIN)


def put_camera(c: httpx.Client, sid: str, body: dict, timeout_s: float = 5.0) -> httpx.Response:
    # The sensor row's commit can land just after POST /sensors answers (session teardown after
    # the response): retry the 404 briefly.
    deadline = time.monotonic() + timeout_s
    while (r := c.put(f"/cameras/{sid}", json=body)).status_code == 404 and time.monotonic() < deadline:
        time.sleep(0.05)
    return r


def _run(argv: list[str]) -> int:
    args = build_parser().parse_args(["calibrate", *argv])
    return int(args.func(args))


def test_needs_a_token(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("SMARTEDGE_ADMIN_TOKEN", raising=False)
    assert _run(["--server", "http://127.0.0.1:9"]) == 2
    assert "admin token" in capsys.readouterr().err


def test_refused_run_and_a_run_that_sees_nobody(settings: Settings, capsys: pytest.CaptureFixture[str]) -> None:
    with LiveServer(settings) as server:
        # no cameras yet: the server refuses, the CLI says why
        assert _run(["--server", server.base_url, "--token", ADMIN]) == 2
        assert "at least 2 cameras" in capsys.readouterr().err
        admin = {"Authorization": f"Bearer {ADMIN}"}
        with httpx.Client(base_url=server.base_url + "/api/v1", headers=admin) as c:
            for i, sid in enumerate(("a", "b")):
                assert c.post("/sensors", json={"sensor_id": sid}).status_code == 201
                T = np.eye(4)
                T[0, 3] = i
                body = {"intrinsics": INTRINSICS.model_dump(), "extrinsics": Extrinsics.from_matrix(T).model_dump()}
                assert put_camera(c, sid, body).status_code == 200
        # cameras but no people: stopped at the timeout, nothing applied, every camera named
        code = _run(["--server", server.base_url, "--token", ADMIN, "--timeout", "1", "--duration", "30"])
        out = capsys.readouterr()
        assert code == 1
        assert "not applied: unconstrained cameras" in out.err
        assert "no person seen" in out.out
        with httpx.Client(base_url=server.base_url + "/api/v1") as c:
            runs = c.get("/calibration/runs").json()
        assert [r["status"] for r in runs] == ["stopped"]
