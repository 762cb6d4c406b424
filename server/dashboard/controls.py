"""The 3D view's controls: feedback on/off, pause, record, and a calibration run's start/stop/apply.

Calibration goes through the backend's own REST API (loopback, admin token) rather than into the
calibration code, so the view depends only on the HTTP contract and every action is authorised and
logged the same way as from the console.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, Protocol

import httpx
import viser

from server.logs import kv

log = logging.getLogger(__name__)

CALIBRATION_RUNS_PATH: Final = "/api/v1/calibration/runs"
HTTP_TIMEOUT_S: Final = 10.0


class Controls(Protocol):
    """What the controls act on (the hub and the REST API in the server; fakes in tests)."""

    def feedback_enabled(self) -> bool: ...
    def set_feedback_enabled(self, enabled: bool) -> None: ...
    def calibration(self, action: str) -> str:
        """Run `action` ("start", "stop" or "apply") and return a one-line status for the panel."""
        ...


def run_summary(body: Any) -> str:
    """One line about a calibration run body, whatever optional fields it carries."""
    if not isinstance(body, dict):
        return str(body)[:120]
    run_id = body.get("id", body.get("run_id", "?"))
    parts = [f"run {run_id}", str(body.get("state", body.get("status", "?")))]
    if body.get("cycles") is not None:
        parts.append(f"{body['cycles']} cycles")
    residual = body.get("residual_px", body.get("reprojection_error_px"))
    if isinstance(residual, int | float):
        parts.append(f"{residual:.2f} px")
    return " · ".join(parts)


@dataclass
class RestControls:
    """Controls of the running backend: feedback via the hub, calibration via REST on `api_base_url`."""

    api_base_url: str
    admin_token: str
    get_feedback: Callable[[], bool]
    set_feedback: Callable[[bool], None]
    run_id: int | str | None = None
    transport: httpx.BaseTransport | None = None  # tests inject a mock; None = real sockets

    def feedback_enabled(self) -> bool:
        return self.get_feedback()

    def set_feedback_enabled(self, enabled: bool) -> None:
        self.set_feedback(enabled)
        log.info(kv("feedback_toggled", enabled=enabled, by="3d_view"))

    def calibration(self, action: str) -> str:
        if action not in ("start", "stop", "apply"):
            raise ValueError(f"unknown calibration action {action!r}; expected start, stop or apply")
        if action != "start" and self.run_id is None:
            return "no run started from this view"
        url = self.api_base_url.rstrip("/") + CALIBRATION_RUNS_PATH
        url = url if action == "start" else f"{url}/{self.run_id}/{action}"
        try:
            with httpx.Client(transport=self.transport, timeout=HTTP_TIMEOUT_S) as http:
                r = http.post(url, json={} if action == "start" else None,
                              headers={"Authorization": f"Bearer {self.admin_token}"})
        except httpx.HTTPError as e:
            return f"{action} failed: {e}"
        log.info(kv("calibration_action", action=action, by="3d_view", status=r.status_code))
        if r.status_code >= 400:
            return f"{action}: HTTP {r.status_code} {r.text[:80]}"
        body = r.json() if r.content else {}
        if action == "start" and isinstance(body, dict):
            self.run_id = body.get("id", body.get("run_id"))
        return run_summary(body)


class ControlsPanel:
    """GUI folder "Controls". `paused` and `recording` are read by the Dashboard on each update."""

    def __init__(self, gui: viser.GuiApi, controls: Controls | None, can_record: bool) -> None:
        self._controls = controls
        with gui.add_folder("Controls"):
            self.pause = gui.add_checkbox("pause view", initial_value=False)
            self.record = gui.add_checkbox("record", initial_value=False, visible=can_record,
                                           hint="append the scenes this view draws to a JSON-lines file")
            self.record_path = gui.add_text("recording", "–", disabled=True, visible=can_record)
            self.feedback: viser.GuiCheckboxHandle | None = None
            self.calibration_status: viser.GuiTextHandle | None = None
            if controls is not None:
                self._add_backend_controls(gui, controls)

    def _add_backend_controls(self, gui: viser.GuiApi, controls: Controls) -> None:
        feedback = self.feedback = gui.add_checkbox("feedback", initial_value=controls.feedback_enabled())

        @feedback.on_update
        def _(_: viser.GuiEvent[viser.GuiCheckboxHandle]) -> None:
            controls.set_feedback_enabled(feedback.value)

        status = self.calibration_status = gui.add_text("calibration run", "–", disabled=True)
        for action in ("start", "stop", "apply"):
            button = gui.add_button(f"{action} calibration run")

            @button.on_click
            def _(_: viser.GuiEvent[viser.GuiButtonHandle], action: str = action) -> None:
                status.value = controls.calibration(action)

    @property
    def paused(self) -> bool:
        return bool(self.pause.value)
