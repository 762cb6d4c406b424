"""The per-sensor 2D panel: detections and feedback drawn where their pixels are, re-sent only on change."""

from __future__ import annotations

import numpy as np

from api.messages import Feedback, FeedbackPerson, Percepts, PersonPercept
from server.dashboard import Dashboard
from server.dashboard.palette import track_rgb
from server.dashboard.sensor_2d import BACKGROUND_RGB, DETECTED_RGB, panel_shape_px, render_sensor_2d
from server.dashboard.synthetic import ring_cameras, walking_scene

WIDTH_PX, HEIGHT_PX = 1280, 720


def column_uv(x_px: float) -> list[list[float]]:
    """17 keypoints on a vertical line at x_px from y=100 to y=620 (so every COCO bone is vertical)."""
    return [[x_px, 100.0 + 520.0 * j / 16] for j in range(17)]


def percepts(frame_index: int, x_px: float) -> Percepts:
    person = PersonPercept(box_px=[x_px - 50, 100, x_px + 50, 620], score=0.9, uv_px=column_uv(x_px),
                           confidence=[0.9] * 17, cov_px2=[[4.0, 0.0, 4.0]] * 17)
    return Percepts(frame_index=frame_index, capture_time_s=1.0, persons=[person])


def feedback(frameset_id: int, x_px: float, track_id: int) -> Feedback:
    person = FeedbackPerson(track_id=track_id, box_px=[x_px - 50, 100, x_px + 50, 620], uv_px=column_uv(x_px),
                            cov_px2=[[4.0, 0.0, 4.0]] * 17, confidence=[0.8] * 17, occluded=[False] * 17)
    return Feedback(frameset_id=frameset_id, capture_time_s=1.0, source_capture_time_s=1.0, server_time_s=1.1,
                    persons=[person])


def columns_with(image: np.ndarray, rgb: tuple[int, int, int]) -> set[int]:
    rows = slice(30, image.shape[0])  # below the legend text
    return set(np.flatnonzero(np.all(image[rows] == rgb, axis=2).any(axis=0)).tolist())


def test_panel_keeps_the_sensor_aspect() -> None:
    assert panel_shape_px(1280, 720) == (180, 320)
    assert panel_shape_px(640, 480, 200) == (150, 200)


def test_empty_panel_is_background() -> None:
    image = render_sensor_2d(None, None, WIDTH_PX, HEIGHT_PX)
    assert image.shape == (180, 320, 3) and image.dtype == np.uint8
    assert np.all(image[30:] == BACKGROUND_RGB)


def test_detections_and_feedback_land_at_their_scaled_pixels() -> None:
    # Detection at x=320 px -> panel column 80; feedback at x=960 px -> column 240 (scale 1/4).
    image = render_sensor_2d(percepts(1, 320.0), feedback(1, 960.0, track_id=3), WIDTH_PX, HEIGHT_PX)
    white = columns_with(image, DETECTED_RGB)
    coloured = columns_with(image, track_rgb(3))
    assert white and max(abs(c - 80) for c in white) <= 3
    assert coloured and max(abs(c - 240) for c in coloured) <= 4


def test_undetected_joints_are_not_drawn() -> None:
    p = percepts(1, 320.0)
    p.persons[0].confidence = [0.0] * 17
    assert not columns_with(render_sensor_2d(p, None, WIDTH_PX, HEIGHT_PX), DETECTED_RGB)


def test_panel_offers_cameras_and_redraws_only_on_new_messages(dashboard: Dashboard) -> None:
    cameras = ring_cameras(2)
    panel = dashboard.sensor_panel
    dashboard.update(cameras, walking_scene(1, 0.0), {}, {"cam1": percepts(1, 320.0)}, {})
    assert tuple(panel.dropdown.options) == ("cam0", "cam1")
    panel.dropdown.value = "cam1"
    dashboard.update(cameras, walking_scene(2, 0.1), {}, {"cam1": percepts(1, 320.0)}, {})
    first = panel.image.image
    assert columns_with(first, DETECTED_RGB)
    dashboard.update(cameras, walking_scene(3, 0.2), {}, {"cam1": percepts(1, 320.0)}, {})
    assert panel.image.image is first  # same frame: not re-rendered, not re-sent
    dashboard.update(cameras, walking_scene(4, 0.3), {}, {"cam1": percepts(2, 320.0)},
                     {"cam1": feedback(4, 960.0, 1)})
    assert columns_with(panel.image.image, track_rgb(1))
