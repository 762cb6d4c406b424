"""The 3D view's controls: feedback on/off, pause, record, and a calibration run's start/stop/apply.

Calibration goes through the backend's own REST API (loopback, admin token) rather than into the
calibration code, so the view depends only on the HTTP contract and every action is authorised and
logged the same way as from the console.

viser has no authentication: anyone who reaches its port sees the scene. So when the view has
backend controls, every control (these change what the system does or write to disk) acts only for
a browser that has entered the admin token. The token field is per browser (viser's client GUI):
a field in the shared GUI would be synchronised to every connected browser, token included. The
check runs in the server on every action; a refused change is put back.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, Protocol

import httpx
import viser
from pydantic import ValidationError

from api.rest import CalibrationRunState
from server.auth import same_secret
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
    def authorised(self, token: str) -> bool:
        """Whether `token` unlocks the controls (the admin token)."""
        ...


def run_summary(body: Any) -> str:
    """One line about a response: a CalibrationRunState (start, stop) or a CalibrationVersionInfo (apply)."""
    if isinstance(body, dict) and "version" in body and "run_id" not in body:
        return f"applied as calibration version {body['version']}"
    try:
        run = CalibrationRunState.model_validate(body)
    except ValidationError:
        return str(body)[:120]
    parts = [f"run {run.run_id}", run.status, f"{run.cycles} cycles"]
    if run.reprojection_px is not None:
        parts.append(f"{run.reprojection_px:.2f} px")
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

    def authorised(self, token: str) -> bool:
        return same_secret(token.strip(), self.admin_token)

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
            self.run_id = body.get("run_id")
        return run_summary(body)


class ControlsPanel:
    """GUI folder "Controls", and per browser an "admin token" field that unlocks them.

    `paused` and `recording_wanted` are read by the Dashboard on each update. The on_* methods are
    what the widgets call, with the acting browser's client id (None: set by the server itself).
    """

    def __init__(self, server: viser.ViserServer, controls: Controls | None, can_record: bool) -> None:
        gui = server.gui
        self._controls = controls
        self._unlocked: set[int] = set()
        self._client_status: dict[int, viser.GuiTextHandle] = {}
        self._paused = False
        self._recording_wanted = False
        with gui.add_folder("Controls"):
            self.pause = gui.add_checkbox("pause view", initial_value=False)
            self.record = gui.add_checkbox("record", initial_value=False, visible=can_record,
                                           hint="append the scenes this view draws to a JSON-lines file")
            self.record_path = gui.add_text("recording", "–", disabled=True, visible=can_record)
            self.feedback: viser.GuiCheckboxHandle | None = None
            self.calibration_status: viser.GuiTextHandle | None = None
            if controls is not None:
                self._add_backend_controls(gui, controls)
        self.pause.on_update(lambda e: self.on_pause(e.client_id, self.pause.value))
        self.record.on_update(lambda e: self.on_record(e.client_id, self.record.value))
        if controls is not None:
            server.on_client_connect(self._add_token_field)
            server.on_client_disconnect(self._forget)

    def _add_backend_controls(self, gui: viser.GuiApi, controls: Controls) -> None:
        self.feedback = gui.add_checkbox("feedback", initial_value=controls.feedback_enabled())
        feedback = self.feedback
        feedback.on_update(lambda e: self.on_feedback(e.client_id, feedback.value))
        self.calibration_status = gui.add_text("calibration run", "–", disabled=True)
        for action in ("start", "stop", "apply"):
            button = gui.add_button(f"{action} calibration run")
            button.on_click(lambda e, action=action: self.on_calibration(action, e.client_id))

    def _add_token_field(self, client: viser.ClientHandle) -> None:
        """This browser's own token field and status line (not shared with other browsers)."""
        with client.gui.add_folder("Unlock controls", order=-1.0):
            token = client.gui.add_text("admin token", "", hint="the console's admin token; needed by every control")
            self._client_status[client.client_id] = client.gui.add_text("access", "locked", disabled=True)

        @token.on_update
        def _(event: viser.GuiEvent[viser.GuiTextHandle]) -> None:
            # client_id None: the server clearing the field below, not the browser typing.
            if event.client_id is not None and self.unlock(client.client_id, token.value):
                token.value = ""  # not left on screen

    def _forget(self, client: viser.ClientHandle) -> None:
        self._unlocked.discard(client.client_id)
        self._client_status.pop(client.client_id, None)

    def unlock(self, client_id: int, token: str) -> bool:
        """Unlock the controls for this browser if `token` is the admin token (else lock them)."""
        ok = self._controls is not None and self._controls.authorised(token)
        (self._unlocked.add if ok else self._unlocked.discard)(client_id)
        self._tell(client_id, "unlocked" if ok else "wrong token: locked")
        # Text fields update per keystroke: a refusal is routine while typing.
        log.log(logging.INFO if ok else logging.DEBUG, kv("view_controls_unlock", client=client_id, ok=ok))
        return ok

    def allowed(self, client_id: int | None) -> bool:
        """None is the server itself; without backend controls there is no token to ask for."""
        return client_id is None or self._controls is None or client_id in self._unlocked

    def _refuse(self, client_id: int | None, what: str) -> bool:
        if self.allowed(client_id):
            return False
        self._tell(client_id, f"locked: enter the admin token to {what}")
        log.info(kv("view_control_refused", client=client_id, control=what))
        return True

    def _tell(self, client_id: int | None, text: str) -> None:
        status = self._client_status.get(client_id) if client_id is not None else None
        if status is not None:
            status.value = text

    def on_pause(self, client_id: int | None, requested: bool) -> None:
        if self._refuse(client_id, "pause"):
            self.pause.value = self._paused  # put back (a server-side set, so it passes)
            return
        self._paused = requested

    def on_record(self, client_id: int | None, requested: bool) -> None:
        if self._refuse(client_id, "record"):
            self.record.value = self._recording_wanted
            return
        self._recording_wanted = requested

    def on_feedback(self, client_id: int | None, requested: bool) -> None:
        assert self._controls is not None and self.feedback is not None
        current = self._controls.feedback_enabled()
        if self._refuse(client_id, "toggle feedback"):
            self.feedback.value = current
        elif requested != current:
            self._controls.set_feedback_enabled(requested)

    def on_calibration(self, action: str, client_id: int | None) -> None:
        assert self._controls is not None and self.calibration_status is not None
        if not self._refuse(client_id, f"{action} a calibration run"):
            self.calibration_status.value = self._controls.calibration(action)

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def recording_wanted(self) -> bool:
        return self._recording_wanted
