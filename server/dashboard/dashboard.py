"""The live 3D view: a viser server showing cameras, fused skeletons, trails, joint uncertainty, the
semantic voxel map, a running calibration run's estimates and a per-sensor 2D panel (detections
beside feedback), with controls (feedback and its gains, pause, record, calibration).

Threading: viser's scene and GUI calls are meant to be made from ordinary (non-asyncio) threads —
every outgoing message goes through a locked buffer and wakes viser's own event loop with
call_soon_threadsafe, and redundant updates of one node's property coalesce in that buffer, so a
slow browser never makes the buffer grow. The Dashboard keeps its own drawn-state cache, which one
lock serialises: update() may be called from any thread, but concurrent calls take turns.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import viser

from api.camera import CameraModel
from api.messages import Feedback, Percepts
from api.rest import SceneState
from server.dashboard.calibration_layer import CalibrationLayer, RunSource
from server.dashboard.camera_layer import CameraLayer
from server.dashboard.controls import Controls, ControlsPanel
from server.dashboard.geometry import initial_view
from server.dashboard.map_layer import MapLayer, MapSource
from server.dashboard.palette import SENSOR_STATUSES
from server.dashboard.panel import Panel
from server.dashboard.person_layer import PersonLayer
from server.dashboard.sensor_2d import SensorPanel
from server.dashboard.trails import DEFAULT_TRAIL_WINDOW_S
from server.dashboard.uncertainty_layer import UncertaintyLayer
from server.logs import kv
from server.scene_log import SceneLog

log = logging.getLogger(__name__)

FLOOR_SIZE_M = 20.0
# Where a browser's view starts before any camera is known (world frame, z up); once cameras are
# drawn, new browsers start from a view framing them all (geometry.initial_view).
INITIAL_CAMERA_POSITION_M = (5.5, -5.5, 4.0)
INITIAL_LOOK_AT_M = (0.0, 0.0, 1.0)


class _Drawing:
    """Everything that exists only while the viser server runs."""

    def __init__(self, server: viser.ViserServer, trail_window_s: float, controls: Controls | None,
                 record_dir: Path | None, map_source: MapSource | None = None,
                 calibration_source: RunSource | None = None) -> None:
        self.server = server
        server.scene.set_up_direction("+z")
        server.initial_camera.position = INITIAL_CAMERA_POSITION_M
        server.initial_camera.look_at = INITIAL_LOOK_AT_M
        server.scene.add_grid(
            "/floor", width=FLOOR_SIZE_M, height=FLOOR_SIZE_M, plane="xy", cell_size=0.5, section_size=1.0
        )
        self.cameras = CameraLayer(server.scene)
        self.persons = PersonLayer(server.scene, trail_window_s=trail_window_s)
        self.uncertainty = UncertaintyLayer(server.scene)
        self.map = MapLayer(server.scene, map_source)
        self.calibration = CalibrationLayer(server.scene, calibration_source)
        layers = {
            "cameras": self.cameras.frame,
            "skeletons": self.persons.skeleton_frame,
            "trails": self.persons.trail_frame,
            "uncertainty": self.uncertainty.frame,
        }
        if map_source is not None:
            layers["voxel map"] = self.map.frame
        if calibration_source is not None:
            layers["calibration run"] = self.calibration.frame
        self.panel = Panel(server.gui, layers)
        self.controls = ControlsPanel(server, controls, can_record=record_dir is not None)
        self.sensor_panel = SensorPanel(server.gui)
        self.record_dir = record_dir
        self.recording: SceneLog | None = None
        self.last_frameset_id: int | None = None
        self.framed_ids: frozenset[str] = frozenset()

    def frame_cameras(self, cameras: Mapping[str, CameraModel]) -> None:
        """Point new browsers' initial view at the cameras whenever the set of cameras changes."""
        ids = frozenset(cameras)
        if ids == self.framed_ids or not ids:
            return
        centres = np.array([cameras[sid].T_world_camera[:3, 3] for sid in sorted(ids)])
        position, look_at = initial_view(centres)
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        self.framed_ids = ids

    def follow_record_toggle(self) -> None:
        """Open or close the recording to match the checkbox (called on the drawing thread)."""
        wanted = self.controls.recording_wanted
        if wanted and self.recording is None and self.record_dir is not None:
            path = self.record_dir / f"view-{datetime.now(UTC):%Y%m%dT%H%M%SZ}.jsonl"
            self.recording = SceneLog(path)
            self.controls.record_path.value = str(path)
            log.info(kv("view_recording_started", path=path))
        elif not wanted and self.recording is not None:
            self.recording.close()
            self.recording = None
            log.info(kv("view_recording_stopped"))

    def close(self) -> None:
        if self.recording is not None:
            self.recording.close()
            self.recording = None


class Dashboard:
    """The 3D view served on http://host:port/ (port 0 picks a free port; see `port` after start)."""

    def __init__(
        self, host: str = "127.0.0.1", port: int = 8081, trail_window_s: float = DEFAULT_TRAIL_WINDOW_S,
        controls: Controls | None = None, record_dir: Path | None = None,
        map_source: MapSource | None = None, calibration_source: RunSource | None = None,
    ) -> None:
        """`controls`: what the feedback and calibration controls act on (none: those are not shown);
        `record_dir`: where the record control writes (none: no record control); `map_source`:
        the semantic voxel map (server.mapping.service.MappingService) for the voxel-map layer
        (none: no such layer); `calibration_source`: the running calibration run's state, None when
        none runs (server.hub.Hub.running_calibration), read ≤ 1 Hz (none: no such layer)."""
        self.host = host
        self._requested_port = port
        self._trail_window_s = trail_window_s
        self._controls = controls
        self._record_dir = record_dir
        self._map_source = map_source
        self._calibration_source = calibration_source
        self._lock = threading.Lock()
        self._drawing: _Drawing | None = None

    @property
    def port(self) -> int:
        """The bound port (differs from the requested one when it was 0 or taken)."""
        return self._require().server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def server(self) -> viser.ViserServer:
        return self._require().server

    @property
    def cameras(self) -> CameraLayer:
        return self._require().cameras

    @property
    def persons(self) -> PersonLayer:
        return self._require().persons

    @property
    def panel(self) -> Panel:
        return self._require().panel

    @property
    def uncertainty(self) -> UncertaintyLayer:
        return self._require().uncertainty

    @property
    def map(self) -> MapLayer:
        return self._require().map

    @property
    def calibration(self) -> CalibrationLayer:
        return self._require().calibration

    @property
    def controls(self) -> ControlsPanel:
        return self._require().controls

    @property
    def sensor_panel(self) -> SensorPanel:
        return self._require().sensor_panel

    @property
    def client_count(self) -> int:
        """Browsers connected to the view right now (0 when not started)."""
        drawing = self._drawing
        return 0 if drawing is None else len(drawing.server.get_clients())

    def start(self) -> None:
        with self._lock:
            if self._drawing is not None:
                raise RuntimeError("dashboard already started")
            server = viser.ViserServer(
                host=self.host, port=self._requested_port, label="smartedge", verbose=False
            )
            try:
                self._drawing = _Drawing(server, self._trail_window_s, self._controls, self._record_dir,
                                         self._map_source, self._calibration_source)
            except BaseException:
                server.stop()
                raise

    def stop(self) -> None:
        """Stop serving; idempotent. A later update() raises until start() is called again."""
        with self._lock:
            if self._drawing is not None:
                self._drawing.close()
                self._drawing.server.stop()
                self._drawing = None

    def update(
        self,
        cameras: Mapping[str, CameraModel],
        scene: SceneState,
        sensor_status: Mapping[str, str],
        percepts: Mapping[str, Percepts] | None = None,
        feedback: Mapping[str, Feedback] | None = None,
    ) -> None:
        """Show this state. Idempotent: only nodes whose drawn values changed are sent.

        `sensor_status` maps sensor id to "live", "stale", "error" or "offline" (cameras without an
        entry are shown offline); an unknown status raises ValueError before anything is drawn.
        `percepts` / `feedback`: each sensor's latest, for the 2D panel. While "pause view" is
        ticked nothing changes (recording pauses too).
        """
        unknown = {s for s in sensor_status.values() if s not in SENSOR_STATUSES}
        if unknown:
            raise ValueError(f"unknown sensor status {sorted(unknown)}; expected one of {SENSOR_STATUSES}")
        with self._lock:
            drawing = self._require()
            if drawing.controls.paused:
                return
            drawing.follow_record_toggle()
            drawing.frame_cameras(cameras)
            time_s = scene.capture_time_s if scene.capture_time_s is not None else time.monotonic()
            new_frame = scene.frameset_id != drawing.last_frameset_id
            # Read before the batch: it may wait for the run's lock (≤ 1 Hz, this thread only).
            run_due, run = drawing.calibration.poll()
            # One atomic batch per update, so a browser never shows half a frame.
            with drawing.server.atomic():
                drawing.cameras.update(cameras, sensor_status)
                drawing.persons.update(scene.persons, time_s, new_frame)
                drawing.uncertainty.update(scene.persons)
                if run_due:
                    drawing.calibration.draw(run, cameras)
                drawing.panel.update(scene, sensor_status)
                drawing.sensor_panel.update(
                    {sid: (c.intrinsics.width_px, c.intrinsics.height_px) for sid, c in cameras.items()},
                    percepts or {}, feedback or {},
                )
            # Outside the frame's batch: a (≤ 1 Hz) map redraw must not hold up the skeletons.
            drawing.map.update()
            if new_frame and drawing.recording is not None:
                drawing.recording.write(scene)
            drawing.last_frameset_id = scene.frameset_id

    def _require(self) -> _Drawing:
        if self._drawing is None:
            raise RuntimeError("dashboard is not started")
        return self._drawing
