"""The GUI panel: read-outs of the fused scene and layer toggles."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping

import viser

from api.rest import SceneState
from server.dashboard.palette import SENSOR_STATUSES


def _text(value: float | None, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def readout_texts(scene: SceneState, sensor_status: Mapping[str, str]) -> dict[str, str]:
    """The panel's read-outs as strings, keyed by their GUI label."""
    counts = Counter(sensor_status.values())
    sensors = ", ".join(f"{counts[s]} {s}" for s in SENSOR_STATUSES if counts[s]) or "none"
    return {
        "frameset": str(scene.frameset_id),
        "capture time (s)": _text(scene.capture_time_s, ".3f"),
        "persons": str(len(scene.persons)),
        "fusion (ms)": _text(scene.fusion_ms, ".1f"),
        "sensors": sensors,
    }


class Panel:
    """Read-outs (only re-sent when their text changes) and checkboxes that show/hide layer frames."""

    def __init__(self, gui: viser.GuiApi, layers: Mapping[str, viser.FrameHandle]) -> None:
        self._readouts: dict[str, viser.GuiTextHandle] = {}
        with gui.add_folder("Fused scene"):
            empty = SceneState(frameset_id=0, capture_time_s=None, persons=[])
            for label, text in readout_texts(empty, {}).items():
                self._readouts[label] = gui.add_text(label, text, disabled=True)
        self._layers = dict(layers)
        self.toggles: dict[str, viser.GuiCheckboxHandle] = {}
        with gui.add_folder("Layers"):
            for name, frame in self._layers.items():
                self.toggles[name] = self._add_toggle(gui, name, frame.visible)

    def _add_toggle(self, gui: viser.GuiApi, name: str, visible: bool) -> viser.GuiCheckboxHandle:
        checkbox = gui.add_checkbox(name, initial_value=visible)

        @checkbox.on_update
        def _(_: viser.GuiEvent[viser.GuiCheckboxHandle]) -> None:
            self.show_layer(name, checkbox.value)

        return checkbox

    def show_layer(self, name: str, visible: bool) -> None:
        """Show or hide a layer (what its checkbox does); keeps the checkbox in step when called
        from the server side. Safe from any thread: it only assigns viser properties."""
        self._layers[name].visible = visible
        self.toggles[name].value = visible

    def readouts(self) -> dict[str, str]:
        return {label: handle.value for label, handle in self._readouts.items()}

    def update(self, scene: SceneState, sensor_status: Mapping[str, str]) -> None:
        for label, text in readout_texts(scene, sensor_status).items():
            handle = self._readouts[label]
            if handle.value != text:
                handle.value = text
