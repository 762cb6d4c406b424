"""The backend's FeedbackGains reach the sensor's perception: its FeedbackSettings α, β, enabled."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from api.camera import Intrinsics
from api.messages import FeedbackGains, PersonPercept
from edge_client.daemon import Sensor, apply_feedback_gains
from edge_client.perception.bottomup import BottomUpPerception
from edge_client.perception.feedback_fusion import ALPHA_PAPER, BETA_PAPER, FeedbackSettings
from edge_client.perception.topdown import TopDownPerception, TopDownSettings
from edge_client.settings import Settings
from edge_client.sources.base import SourceFrame


class NoFrames:
    intrinsics = Intrinsics(K=[[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]], distortion=[0.0] * 5,
                            width_px=640, height_px=480)
    extrinsics_guess = None
    nominal_rate_hz = 30.0

    def frames(self) -> Iterator[SourceFrame]:
        return iter(())

    def close(self) -> None:
        pass


class NoSettings:
    def perceive(self, frame: SourceFrame, feedback: object) -> list[PersonPercept]:
        return []


def _sensor(perception: object) -> Sensor:
    settings = Settings(server_url="http://127.0.0.1:9", sensor_id="cam_1", token="t" * 16)
    return Sensor(settings, NoFrames(), perception)  # type: ignore[arg-type]


def test_the_daemons_handler_changes_its_perceptions_gains() -> None:
    perception = TopDownPerception(TopDownSettings(feedback=FeedbackSettings(min_iou=0.4)))
    sensor = _sensor(perception)
    assert (perception.settings.feedback.alpha, perception.settings.feedback.beta) == (ALPHA_PAPER, BETA_PAPER)
    # As the link hands it over after the handshake.
    sensor.link._dispatch(FeedbackGains(alpha=0.3, beta=0.5, enabled=False), 0.0)
    fs = perception.settings.feedback
    assert (fs.alpha, fs.beta, fs.enabled) == (0.3, 0.5, False)
    assert fs.min_iou == 0.4  # everything else kept
    assert sensor.link.stats.gains_received == 1


def test_bottom_up_perception_takes_them_too() -> None:
    perception = BottomUpPerception()
    other = perception.settings
    assert apply_feedback_gains(perception, FeedbackGains(alpha=0.05, beta=0.9))
    assert (perception.settings.feedback.alpha, perception.settings.feedback.beta) == (0.05, 0.9)
    assert perception.settings.min_parts == other.min_parts


def test_a_perception_without_feedback_settings_is_left_alone() -> None:
    perception = NoSettings()
    assert not apply_feedback_gains(perception, FeedbackGains(alpha=0.1, beta=0.1))
    assert not hasattr(perception, "settings")


@pytest.mark.parametrize("enabled", [True, False])
def test_gains_from_the_wire_keep_the_sensors_rule(enabled: bool) -> None:
    perception = TopDownPerception()
    assert apply_feedback_gains(perception, FeedbackGains(alpha=0.0, beta=0.99, enabled=enabled))
    assert perception.settings.feedback.enabled is enabled
