"""The 3D view's controls: feedback on/off and its gains (α, β), pause, record, and a calibration
run's start/stop/apply.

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
# What the sliders show before anyone set gains: the sensors' default, the paper's α, β
# (edge_client.perception.feedback_fusion.ALPHA_PAPER / BETA_PAPER; the server does not import the
# sensor package).
DEFAULT_GAINS: Final = (0.15, 0.75)
GAIN_STEP: Final = 0.01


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


class GainControls(Protocol):
    """Optional part of Controls: the sensors' feedback fusion gains (sliders shown when present)."""

    def feedback_gains(self) -> tuple[float, float] | None:
        """(α, β) last sent to the sensors; None while each sensor keeps its own."""
        ...
    def set_feedback_gains(self, alpha: float, beta: float) -> None:
        """Send α, β to every sensor (α, β ≥ 0, α+β < 1; raises ValueError otherwise)."""
        ...


def has_gain_controls(controls: object) -> bool:
    return callable(getattr(controls, "feedback_gains", None)) and callable(
        getattr(controls, "set_feedback_gains", None))


def check_gains(alpha: float, beta: float) -> None:
    """The sensors' rule (edge_client.perception.feedback_fusion.check_gains), checked up front."""
    if not (alpha >= 0 and beta >= 0 and alpha + beta < 1):
        raise ValueError(f"gains must be α, β ≥ 0 with α+β < 1 (got α {alpha:g}, β {beta:g})")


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
    get_gains: Callable[[], tuple[float, float] | None] = lambda: None
    set_gains: Callable[[float, float], None] | None = None  # None: no gain sliders

    def feedback_gains(self) -> tuple[float, float] | None:
        return self.get_gains()

    def set_feedback_gains(self, alpha: float, beta: float) -> None:
        if self.set_gains is None:
            raise RuntimeError("these controls cannot set feedback gains")
        check_gains(alpha, beta)
        self.set_gains(alpha, beta)
        log.info(kv("feedback_gains_changed", alpha=alpha, beta=beta, by="3d_view"))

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


def _gains_text(gains: tuple[float, float] | None) -> str:
    if gains is None:
        return "each sensor's own"
    return f"α {gains[0]:.2f} · β {gains[1]:.2f} sent to the sensors"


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
        self._putting_back = False
        with gui.add_folder("Controls"):
            self.pause = gui.add_checkbox("pause view", initial_value=False)
            self.record = gui.add_checkbox("record", initial_value=False, visible=can_record,
                                           hint="append the scenes this view draws to a JSON-lines file")
            self.record_path = gui.add_text("recording", "–", disabled=True, visible=can_record)
            self.feedback: viser.GuiCheckboxHandle | None = None
            self.alpha: viser.GuiSliderHandle[float] | None = None
            self.beta: viser.GuiSliderHandle[float] | None = None
            self.gains_status: viser.GuiTextHandle | None = None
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
        if has_gain_controls(controls) and getattr(controls, "set_gains", True) is not None:
            self._add_gain_sliders(gui, controls)  # type: ignore[arg-type]
        self.calibration_status = gui.add_text("calibration run", "–", disabled=True)
        for action in ("start", "stop", "apply"):
            button = gui.add_button(f"{action} calibration run")
            button.on_click(lambda e, action=action: self.on_calibration(action, e.client_id))

    def _add_gain_sliders(self, gui: viser.GuiApi, controls: GainControls) -> None:
        current = controls.feedback_gains()
        alpha0, beta0 = current if current is not None else DEFAULT_GAINS
        hint = "feedback fusion gain the sensors use; α+β must stay below 1"
        self.alpha = gui.add_slider("feedback α", min=0.0, max=1.0 - GAIN_STEP, step=GAIN_STEP,
                                    initial_value=alpha0, hint=hint)
        self.beta = gui.add_slider("feedback β", min=0.0, max=1.0 - GAIN_STEP, step=GAIN_STEP,
                                   initial_value=beta0, hint=hint)
        self.gains_status = gui.add_text("gains", _gains_text(current), disabled=True)
        alpha, beta = self.alpha, self.beta
        alpha.on_update(lambda e: self.on_gains(e.client_id, alpha.value, beta.value))
        beta.on_update(lambda e: self.on_gains(e.client_id, alpha.value, beta.value))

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

    def on_gains(self, client_id: int | None, alpha: float, beta: float) -> None:
        """A slider moved: send α, β to the sensors, or put the sliders back (locked, α+β ≥ 1)."""
        assert self.alpha is not None and self.beta is not None and self.gains_status is not None
        controls: GainControls = self._controls  # type: ignore[assignment]
        if self._putting_back:
            return
        current = controls.feedback_gains()
        shown = current if current is not None else DEFAULT_GAINS
        alpha, beta = round(float(alpha), 6), round(float(beta), 6)
        if (alpha, beta) == tuple(shown):
            return
        if not self._refuse(client_id, "change the feedback gains"):
            try:
                controls.set_feedback_gains(alpha, beta)
            except ValueError as e:
                self.gains_status.value = f"refused: {e}"
            else:
                self.gains_status.value = _gains_text((alpha, beta))
                return
        self._putting_back = True  # the sets below call back here; they must not send anything
        try:
            self.alpha.value, self.beta.value = shown
        finally:
            self._putting_back = False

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
