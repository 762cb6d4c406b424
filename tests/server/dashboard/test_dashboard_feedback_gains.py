"""Feedback gains: the 3D view's α/β sliders (admin-gated) and the hub sending FeedbackGains to the
sensors on change and to each sensor on connect."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import ValidationError
from sqlalchemy.orm import sessionmaker

from api.messages import Capability, Encoding, FeedbackGains, _Msg
from server.dashboard import Dashboard
from server.dashboard.controls import DEFAULT_GAINS, check_gains
from server.fusion.passthrough import PassThroughPipeline
from server.hub import Hub
from server.settings import Settings

ADMIN_TOKEN = "admin-token-0123456789"
LOCKED, UNLOCKED = 7, 8


class GainFakeControls:
    def __init__(self) -> None:
        self.gains: tuple[float, float] | None = None
        self.sent: list[tuple[float, float]] = []

    def feedback_enabled(self) -> bool:
        return True

    def set_feedback_enabled(self, enabled: bool) -> None:
        pass

    def calibration(self, action: str) -> str:
        return action

    def authorised(self, token: str) -> bool:
        return token == ADMIN_TOKEN

    def feedback_gains(self) -> tuple[float, float] | None:
        return self.gains

    def set_feedback_gains(self, alpha: float, beta: float) -> None:
        check_gains(alpha, beta)
        self.gains = (alpha, beta)
        self.sent.append((alpha, beta))


@pytest.fixture
def view() -> Iterator[tuple[Dashboard, GainFakeControls]]:
    controls = GainFakeControls()
    dash = Dashboard(host="127.0.0.1", port=0, controls=controls)
    dash.start()
    try:
        dash.controls.unlock(UNLOCKED, ADMIN_TOKEN)
        yield dash, controls
    finally:
        dash.stop()


def test_sliders_change_the_gains_only_for_an_unlocked_browser(view: tuple[Dashboard, GainFakeControls]) -> None:
    dash, controls = view
    panel = dash.controls
    assert panel.alpha is not None and panel.beta is not None
    assert (panel.alpha.value, panel.beta.value) == DEFAULT_GAINS
    panel.on_gains(LOCKED, 0.3, 0.5)
    assert controls.sent == []
    assert (panel.alpha.value, panel.beta.value) == DEFAULT_GAINS  # put back
    panel.on_gains(UNLOCKED, 0.3, 0.5)
    assert controls.sent == [(0.3, 0.5)]
    assert panel.gains_status is not None and "0.30" in panel.gains_status.value


def test_gains_summing_to_one_are_refused_and_put_back(view: tuple[Dashboard, GainFakeControls]) -> None:
    dash, controls = view
    panel = dash.controls
    panel.on_gains(UNLOCKED, 0.5, 0.5)
    assert controls.sent == []
    assert panel.gains_status is not None and panel.gains_status.value.startswith("refused")
    assert panel.alpha is not None and panel.beta is not None
    assert (panel.alpha.value, panel.beta.value) == DEFAULT_GAINS


class RecordingLink:
    def __init__(self) -> None:
        self.sent: list[_Msg] = []
        self.dropped_total = 0

    def send(self, message: _Msg) -> None:
        self.sent.append(message)

    def close(self, reason: str) -> None:
        pass


def _gains(link: RecordingLink) -> list[FeedbackGains]:
    return [m for m in link.sent if isinstance(m, FeedbackGains)]


@pytest.fixture
def hub(tmp_path: Path) -> Hub:
    return Hub(Settings(data_dir=tmp_path / "data", admin_token=ADMIN_TOKEN), sessionmaker(),
               PassThroughPipeline())


def test_hub_sends_gains_on_change_and_to_each_sensor_on_connect(hub: Hub) -> None:
    early = RecordingLink()
    hub.attach("cam_0", early, Encoding.json, [Capability.keypoints])
    assert _gains(early) == []  # nobody set gains: the sensor keeps its own
    hub.set_feedback_gains(0.2, 0.6)
    assert [(g.alpha, g.beta, g.enabled) for g in _gains(early)] == [(0.2, 0.6, True)]
    late = RecordingLink()
    hub.attach("cam_1", late, Encoding.json, [Capability.keypoints])
    assert [(g.alpha, g.beta) for g in _gains(late)] == [(0.2, 0.6)]
    hub.set_feedback_enabled(False)  # the switch travels with the gains
    assert [g.enabled for g in _gains(late)] == [True, False]
    assert hub.feedback_enabled is False
    with pytest.raises(ValidationError):
        hub.set_feedback_gains(0.5, 0.5)
    assert len(_gains(early)) == 2
