from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace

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
        assert "not applied: stopped by --timeout" in out.err
        assert "no person seen" in out.out
        with httpx.Client(base_url=server.base_url + "/api/v1") as c:
            runs = c.get("/calibration/runs").json()
        assert [r["status"] for r in runs] == ["stopped"]


def test_an_unreachable_server_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["--server", "http://127.0.0.1:9", "--token", ADMIN]) == 2
    err = capsys.readouterr().err
    assert "cannot reach the server at http://127.0.0.1:9" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("content", [None, "{not json", "[1, 2]"])
def test_a_bad_initial_guess_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None) -> None:
    path = tmp_path / "initial.json"
    if content is not None:
        path.write_text(content)
    assert _run(["--server", "http://127.0.0.1:9", "--token", ADMIN, "--initial", str(path)]) == 2
    assert "--initial:" in capsys.readouterr().err


# what the mocked server's GET /cameras lists: one camera at the origin
CAMERAS = [{"sensor_id": "a", "extrinsics": {"T_world_camera": np.eye(4).tolist()}}]


def _state(status: str) -> dict:
    return {"run_id": 7, "status": status, "elapsed_s": 1.0, "cycles": 0, "hypotheses_total": 0, "hypotheses_used": 0,
            "reprojection_px": None, "cameras": [], "unconstrained": {}, "error": None}


def _mock_server(monkeypatch: pytest.MonkeyPatch, handler) -> list[str]:
    """httpx.Client in the CLI answered by handler(request) -> httpx.Response; returns the requests seen."""
    seen: list[str] = []
    real = httpx.Client

    def client(*args, **kwargs):
        def record(request: httpx.Request) -> httpx.Response:
            seen.append(f"{request.method} {request.url.path}")
            if request.method == "GET" and request.url.path.endswith("/cameras"):
                return httpx.Response(200, json=CAMERAS)
            return handler(request)
        return real(*args, transport=httpx.MockTransport(record), **kwargs)

    monkeypatch.setattr(httpx, "Client", client)
    return seen


def test_a_run_that_disappears_is_reported(monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("smartedge.calibrate_cli.POLL_S", 0.0)

    def handler(request: httpx.Request) -> httpx.Response:
        if request.method == "POST":
            return httpx.Response(201, json=_state("running"))
        return httpx.Response(404, json={"detail": "unknown calibration run 7"})

    seen = _mock_server(monkeypatch, handler)
    assert _run(["--server", "http://backend", "--token", ADMIN]) == 1
    assert "run 7 is no longer on the server (restarted?) (404): unknown calibration run 7" in capsys.readouterr().err
    assert seen == ["GET /api/v1/cameras", "POST /api/v1/calibration/runs", "GET /api/v1/calibration/runs/7"]


def test_an_error_beside_a_finished_run_is_shown(monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    finished = {**_state("finished"), "error": "final bundle adjustment failed: the online estimate stands"}

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/apply"):
            return httpx.Response(200, json={"version": 3})
        return httpx.Response(201, json=finished)

    _mock_server(monkeypatch, handler)
    assert _run(["--server", "http://backend", "--token", ADMIN]) == 0
    out = capsys.readouterr()
    assert "run finished: final bundle adjustment failed" in out.err
    assert "applied as calibration version 3" in out.out


def test_interrupted_asks_the_server_to_stop(monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        if request.method == "POST" and request.url.path.endswith("/stop"):
            return httpx.Response(200, json=_state("stopped"))
        return httpx.Response(201, json=_state("running"))

    def interrupt(_s: float) -> None:
        raise KeyboardInterrupt

    seen = _mock_server(monkeypatch, handler)
    monkeypatch.setattr("smartedge.calibrate_cli.time", SimpleNamespace(monotonic=time.monotonic, sleep=interrupt))
    assert _run(["--server", "http://backend", "--token", ADMIN]) == 130
    assert "nothing applied" in capsys.readouterr().err
    assert seen == ["GET /api/v1/cameras", "POST /api/v1/calibration/runs", "POST /api/v1/calibration/runs/7/stop"]


def _camera_state(T_world_camera: np.ndarray) -> dict:
    return {"sensor_id": "a", "extrinsics": {"T_world_camera": T_world_camera.tolist()}, "sigma_position_m": 0.01,
            "sigma_rotation_deg": 0.1, "observations": 10, "solve_observations": None, "resections": 0,
            "image_coverage": 0.25, "constrained": True, "reason": None,
            "advice": "people seen in only 25% of its image: have people walk through all of this camera's view"}


def test_progress_in_a_log_names_the_bundle_adjustment_and_the_result(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("smartedge.calibrate_cli.POLL_S", 0.0)
    T_end = np.eye(4)
    T_end[:3, 3] = [0.3, 0.4, 0.0]  # 0.5 m from where the run started it
    T_end[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # turned 90° about z
    answers = iter([
        _state("running"),  # the start's answer
        {**_state("running"), "elapsed_s": 30.0},
        {**_state("running"), "elapsed_s": 30.5},  # the same activity within PLAIN_EVERY_S: not printed
        {**_state("running"), "elapsed_s": 30.5, "solving_s": 12.2},
        {**_state("finished"), "elapsed_s": 30.5, "reprojection_px": 3.25, "cameras": [_camera_state(T_end)]},
    ])

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(201 if request.method == "POST" else 200, json=next(answers))

    _mock_server(monkeypatch, handler)
    assert _run(["--server", "http://backend", "--token", ADMIN, "--duration", "60", "--no-apply"]) == 0
    out = capsys.readouterr().out
    assert "\r" not in out  # not a terminal: whole lines
    lines = out.splitlines()
    assert [ln.split("  reproj ")[1] for ln in lines[:3]] == [
        "— px  running", "— px  bundle adjustment 12 s", "3.25 px  finished"]
    assert lines[0].startswith("[###############...............]   30.0/60 s")
    assert "moved 0.500 m / 90.00°" in lines[3] and "image  25%" in lines[3]
    assert lines[4].strip().startswith("people seen in only 25% of its image")  # the advice, on a line of its own
    assert "not applied (--no-apply)" in lines[-1] and "/calibration/runs/7/apply" in lines[-1]


def test_a_refused_setting_is_named_in_one_line(monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    detail = [{"type": "greater_than", "loc": ["body", "duration_s"], "msg": "Input should be greater than 0",
               "input": -5.0, "ctx": {"gt": 0.0}}]
    _mock_server(monkeypatch, lambda request: httpx.Response(422, json={"detail": detail}))
    assert _run(["--server", "http://backend", "--token", ADMIN, "--duration", "-5"]) == 2
    assert capsys.readouterr().err.strip() == "server refused the run (422): duration_s: Input should be greater than 0"


@pytest.mark.parametrize("saved", ["matrices", "cameras list"])
def test_the_initial_guess_from_matrices_or_a_saved_camera_list(
        saved: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    doc = {"a": T.tolist()} if saved == "matrices" else [
        {"sensor_id": "a", "extrinsics": {"T_world_camera": T.tolist()}}, {"sensor_id": "b", "extrinsics": None}]
    path = tmp_path / "initial.json"
    path.write_text(json.dumps(doc))
    bodies: list[dict] = []

    def handler(request: httpx.Request) -> httpx.Response:
        bodies.append(json.loads(request.content))
        return httpx.Response(201, json=_state("stopped"))

    _mock_server(monkeypatch, handler)
    assert _run(["--server", "http://backend", "--token", ADMIN, "--initial", str(path), "--no-apply"]) == 0
    assert bodies[0]["initial_extrinsics"] == {"a": {"T_world_camera": T.tolist()}}
