"""The 3D view's controls: feedback toggle, pause, record, calibration actions over REST, and the
admin token each browser must enter before any of them acts."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api.rest import SceneState
from server.dashboard import Dashboard
from server.dashboard.controls import RestControls, run_summary
from server.dashboard.synthetic import ring_cameras, walking_scene

ADMIN_TOKEN = "admin-token-0123456789"
LOCKED, UNLOCKED = 7, 8  # two browsers' client ids


class FakeControls:
    def __init__(self) -> None:
        self.enabled = True
        self.actions: list[str] = []

    def feedback_enabled(self) -> bool:
        return self.enabled

    def set_feedback_enabled(self, enabled: bool) -> None:
        self.enabled = enabled

    def calibration(self, action: str) -> str:
        self.actions.append(action)
        return f"did {action}"

    def authorised(self, token: str) -> bool:
        return token == ADMIN_TOKEN


@pytest.fixture
def controls() -> FakeControls:
    return FakeControls()


@pytest.fixture
def dashboard(controls: FakeControls, tmp_path: Path) -> Iterator[Dashboard]:
    dash = Dashboard(host="127.0.0.1", port=0, controls=controls, record_dir=tmp_path / "rec")
    dash.start()
    try:
        yield dash
    finally:
        dash.stop()


def test_pause_freezes_the_view(dashboard: Dashboard) -> None:
    cameras = ring_cameras(2)
    dashboard.update(cameras, walking_scene(1, 0.0), {})
    dashboard.controls.pause.value = True
    dashboard.update(cameras, walking_scene(2, 0.1, track_ids=(7,)), {})
    assert dashboard.persons.drawn_ids() == {1, 2}
    dashboard.controls.pause.value = False
    dashboard.update(cameras, walking_scene(3, 0.2, track_ids=(7,)), {})
    assert dashboard.persons.drawn_ids() == {7}


def test_record_writes_each_new_frameset_once(dashboard: Dashboard, tmp_path: Path) -> None:
    cameras = ring_cameras(2)
    dashboard.controls.record.value = True
    for frameset_id in (1, 1, 2, 3):
        dashboard.update(cameras, walking_scene(frameset_id, 0.1 * frameset_id), {})
    dashboard.controls.record.value = False
    dashboard.update(cameras, walking_scene(4, 0.4), {})  # closes the file, not written
    (path,) = (tmp_path / "rec").glob("view-*.jsonl")
    assert dashboard.controls.record_path.value == str(path)
    ids = [SceneState.model_validate(json.loads(line)).frameset_id for line in path.read_text().splitlines()]
    assert ids == [1, 2, 3]


def test_without_controls_there_are_no_backend_buttons() -> None:
    dash = Dashboard(host="127.0.0.1", port=0)
    dash.start()
    try:
        assert dash.controls.feedback is None and dash.controls.calibration_status is None
        assert not dash.controls.record.visible
    finally:
        dash.stop()


def run_state(run_id: int, status: str, cycles: int, reprojection_px: float | None = None) -> dict[str, object]:
    return {"run_id": run_id, "status": status, "reference_camera": "cam_0", "elapsed_s": 1.0,
            "framesets_seen": 10, "framesets_used": 8, "hypotheses_total": 4, "hypotheses_queued": 0,
            "hypotheses_used": 3, "cycles": cycles, "reprojection_px": reprojection_px, "converged": False,
            "cameras": []}


def test_run_summary_reads_the_run_and_version_bodies() -> None:
    assert run_summary(run_state(3, "running", 12, 1.234)) == "run 3 · running · 12 cycles · 1.23 px"
    assert run_summary(run_state(4, "stopped", 0)) == "run 4 · stopped · 0 cycles"
    assert run_summary({"version": 9, "source": "calibration_run"}) == "applied as calibration version 9"
    assert run_summary({"detail": "odd"}) == "{'detail': 'odd'}"


def test_every_control_waits_for_the_browsers_admin_token(dashboard: Dashboard, controls: FakeControls) -> None:
    panel = dashboard.controls
    assert panel.feedback is not None and panel.calibration_status is not None
    assert not panel.unlock(LOCKED, "not-the-token") and panel.unlock(UNLOCKED, ADMIN_TOKEN)

    # A locked browser's changes are put back and reach nothing.
    panel.on_feedback(LOCKED, False)
    panel.on_pause(LOCKED, True)
    panel.on_record(LOCKED, True)
    panel.on_calibration("start", LOCKED)
    assert controls.enabled and controls.actions == []
    assert (panel.feedback.value, panel.pause.value, panel.record.value) == (True, False, False)
    assert not panel.paused and not panel.recording_wanted and panel.calibration_status.value == "–"

    # The unlocked one acts.
    panel.on_feedback(UNLOCKED, False)
    panel.on_pause(UNLOCKED, True)
    panel.on_calibration("start", UNLOCKED)
    assert not controls.enabled and panel.paused and controls.actions == ["start"]
    assert panel.calibration_status.value == "did start"

    # A wrong token later locks that browser again.
    assert not panel.unlock(UNLOCKED, "guess")
    panel.on_calibration("stop", UNLOCKED)
    assert controls.actions == ["start"]


def test_without_backend_controls_the_view_controls_need_no_token() -> None:
    dash = Dashboard(host="127.0.0.1", port=0)
    dash.start()
    try:
        dash.controls.on_pause(LOCKED, True)
        assert dash.controls.paused
    finally:
        dash.stop()


def rest_controls(handler: httpx.MockTransport) -> RestControls:
    state = {"feedback": True}
    return RestControls("http://backend:8000", ADMIN_TOKEN, lambda: state["feedback"],
                        lambda on: state.update(feedback=on), transport=handler)


def test_rest_controls_start_stop_apply_with_the_admin_token() -> None:
    seen: list[tuple[str, str, str]] = []

    def handle(request: httpx.Request) -> httpx.Response:
        seen.append((request.method, request.url.path, request.headers["authorization"]))
        if request.url.path.endswith("/runs"):
            return httpx.Response(201, json=run_state(5, "running", 0))
        if request.url.path.endswith("/apply"):
            return httpx.Response(200, json={"version": 2})
        return httpx.Response(200, json=run_state(5, "stopped", 3, 0.8))

    c = rest_controls(httpx.MockTransport(handle))
    assert c.calibration("stop") == "no run started from this view"
    assert c.calibration("start") == "run 5 · running · 0 cycles"
    assert c.calibration("stop") == "run 5 · stopped · 3 cycles · 0.80 px"
    assert c.calibration("apply") == "applied as calibration version 2"
    assert [p for _, p, _ in seen] == ["/api/v1/calibration/runs", "/api/v1/calibration/runs/5/stop",
                                      "/api/v1/calibration/runs/5/apply"]
    assert {a for _, _, a in seen} == {"Bearer admin-token-0123456789"}
    with pytest.raises(ValueError, match="unknown calibration action"):
        c.calibration("delete")


def test_rest_controls_report_http_errors() -> None:
    c = rest_controls(httpx.MockTransport(lambda r: httpx.Response(404, json={"detail": "Not Found"})))
    assert c.calibration("start").startswith("start: HTTP 404")
    c.set_feedback_enabled(False)
    assert c.feedback_enabled() is False
    assert c.authorised(ADMIN_TOKEN) and c.authorised(f" {ADMIN_TOKEN}\n") and not c.authorised("")
