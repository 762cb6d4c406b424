"""Per-sensor 2D panel without images: what a sensor detected beside the feedback it received.

`render_sensor_2d` is pure (messages in, an RGB array out); `SensorPanel` shows it in the GUI for the
sensor picked in a dropdown, re-rendering only when that sensor's percepts or feedback changed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final

import cv2
import numpy as np
import viser
from numpy.typing import NDArray

from api.joints import COCO_EDGES
from api.messages import Feedback, Percepts
from server.dashboard.palette import track_rgb

PANEL_WIDTH_PX: Final = 320
# Joints below this confidence are not drawn (the detector reports 0 for "not detected").
MIN_CONFIDENCE: Final = 0.1
BACKGROUND_RGB: Final = (24, 24, 28)
DETECTED_RGB: Final = (235, 235, 235)
_EDGES: Final = np.array(COCO_EDGES, dtype=np.int64)


def panel_shape_px(width_px: int, height_px: int, panel_width_px: int = PANEL_WIDTH_PX) -> tuple[int, int]:
    """(rows, cols) of a panel with the sensor image's aspect ratio."""
    return max(1, round(panel_width_px * height_px / width_px)), panel_width_px


def _draw_skeleton(
    canvas: NDArray[np.uint8], uv_px: NDArray[np.float64], visible: NDArray[np.bool_], scale: float,
    rgb: tuple[int, int, int], thickness_px: int, hollow: NDArray[np.bool_] | None = None,
) -> None:
    pts = np.round(uv_px * scale).astype(np.int64)
    for a, b in _EDGES[visible[_EDGES[:, 0]] & visible[_EDGES[:, 1]]]:
        cv2.line(canvas, tuple(map(int, pts[a])), tuple(map(int, pts[b])), rgb, thickness_px, cv2.LINE_AA)
    for j in np.flatnonzero(visible):
        filled = hollow is None or not hollow[j]
        cv2.circle(canvas, tuple(map(int, pts[j])), thickness_px + 1, rgb, -1 if filled else 1, cv2.LINE_AA)


def render_sensor_2d(
    percepts: Percepts | None, feedback: Feedback | None, width_px: int, height_px: int,
    panel_width_px: int = PANEL_WIDTH_PX,
) -> NDArray[np.uint8]:
    """RGB image, shape (rows, panel_width_px, 3): detections in white (thin), feedback in its track's
    colour (thick; occluded joints hollow), both in the sensor's distorted pixel frame scaled down."""
    rows, cols = panel_shape_px(width_px, height_px, panel_width_px)
    canvas = np.empty((rows, cols, 3), dtype=np.uint8)
    canvas[:] = BACKGROUND_RGB
    scale = cols / width_px
    if feedback is not None:
        for person in feedback.persons:
            uv = np.asarray(person.uv_px, dtype=np.float64)
            seen = np.asarray(person.confidence) >= MIN_CONFIDENCE
            _draw_skeleton(canvas, uv, seen, scale, track_rgb(person.track_id), 3,
                           hollow=np.asarray(person.occluded, dtype=bool))
    if percepts is not None:
        for p in percepts.persons:
            uv = np.asarray(p.uv_px, dtype=np.float64)
            _draw_skeleton(canvas, uv, np.asarray(p.confidence) >= MIN_CONFIDENCE, scale, DETECTED_RGB, 1)
    n_det = 0 if percepts is None else len(percepts.persons)
    n_fb = 0 if feedback is None else len(feedback.persons)
    cv2.putText(canvas, f"detected {n_det} (white)  feedback {n_fb} (colour)", (4, 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35, DETECTED_RGB, 1, cv2.LINE_AA)
    return canvas


class SensorPanel:
    """GUI folder with a sensor dropdown and the rendered 2D panel of the chosen sensor."""

    NONE: Final = "(none)"

    def __init__(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Sensor 2D", expand_by_default=False):
            self.dropdown = gui.add_dropdown("sensor", [self.NONE], initial_value=self.NONE)
            self.image = gui.add_image(np.zeros((*panel_shape_px(16, 9), 3), dtype=np.uint8), format="png")
        self._shown_key: tuple[str, int | None, int | None] | None = None

    def update(
        self, sizes_px: Mapping[str, tuple[int, int]], percepts: Mapping[str, Percepts],
        feedback: Mapping[str, Feedback],
    ) -> None:
        """`sizes_px`: (width, height) of each sensor's image — sensors without one are not offered."""
        options = sorted(sizes_px)
        if options and tuple(options) != tuple(self.dropdown.options):
            current = self.dropdown.value
            self.dropdown.options = options  # viser resets the value to the first option
            self.dropdown.value = current if current in options else options[0]
        sensor_id = self.dropdown.value
        if sensor_id not in sizes_px:
            return
        p, f = percepts.get(sensor_id), feedback.get(sensor_id)
        key = (sensor_id, None if p is None else p.frame_index, None if f is None else f.frameset_id)
        if key == self._shown_key:
            return
        self._shown_key = key
        self.image.image = render_sensor_2d(p, f, *sizes_px[sensor_id])
