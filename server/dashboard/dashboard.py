"""The live 3D view: a viser server showing cameras, fused skeletons and trails in the world frame.

Threading: viser's scene and GUI calls are meant to be made from ordinary (non-asyncio) threads —
every outgoing message goes through a locked buffer and wakes viser's own event loop with
call_soon_threadsafe, and redundant updates of one node's property coalesce in that buffer, so a
slow browser never makes the buffer grow. The Dashboard keeps its own drawn-state cache, which one
lock serialises: update() may be called from any thread, but concurrent calls take turns.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping

import viser

from api.camera import CameraModel
from api.rest import SceneState
from server.dashboard.camera_layer import CameraLayer
from server.dashboard.palette import SENSOR_STATUSES
from server.dashboard.panel import Panel
from server.dashboard.person_layer import PersonLayer
from server.dashboard.trails import DEFAULT_TRAIL_WINDOW_S

FLOOR_SIZE_M = 20.0


class _Drawing:
    """Everything that exists only while the viser server runs."""

    def __init__(self, server: viser.ViserServer, trail_window_s: float) -> None:
        self.server = server
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (5.5, -5.5, 4.0)
        server.initial_camera.look_at = (0.0, 0.0, 1.0)
        server.scene.add_grid(
            "/floor", width=FLOOR_SIZE_M, height=FLOOR_SIZE_M, plane="xy", cell_size=0.5, section_size=1.0
        )
        self.cameras = CameraLayer(server.scene)
        self.persons = PersonLayer(server.scene, trail_window_s=trail_window_s)
        self.panel = Panel(
            server.gui,
            {
                "cameras": self.cameras.frame,
                "skeletons": self.persons.skeleton_frame,
                "trails": self.persons.trail_frame,
            },
        )
        self.last_frameset_id: int | None = None


class Dashboard:
    """The 3D view served on http://host:port/ (port 0 picks a free port; see `port` after start)."""

    def __init__(
        self, host: str = "127.0.0.1", port: int = 8081, trail_window_s: float = DEFAULT_TRAIL_WINDOW_S
    ) -> None:
        self.host = host
        self._requested_port = port
        self._trail_window_s = trail_window_s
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

    def start(self) -> None:
        with self._lock:
            if self._drawing is not None:
                raise RuntimeError("dashboard already started")
            server = viser.ViserServer(
                host=self.host, port=self._requested_port, label="smartedge", verbose=False
            )
            try:
                self._drawing = _Drawing(server, self._trail_window_s)
            except BaseException:
                server.stop()
                raise

    def stop(self) -> None:
        """Stop serving; idempotent. A later update() raises until start() is called again."""
        with self._lock:
            if self._drawing is not None:
                self._drawing.server.stop()
                self._drawing = None

    def update(
        self,
        cameras: Mapping[str, CameraModel],
        scene: SceneState,
        sensor_status: Mapping[str, str],
    ) -> None:
        """Show this state. Idempotent: only nodes whose drawn values changed are sent.

        `sensor_status` maps sensor id to "live", "stale", "error" or "offline" (cameras without an
        entry are shown offline); an unknown status raises ValueError before anything is drawn.
        """
        unknown = {s for s in sensor_status.values() if s not in SENSOR_STATUSES}
        if unknown:
            raise ValueError(f"unknown sensor status {sorted(unknown)}; expected one of {SENSOR_STATUSES}")
        with self._lock:
            drawing = self._require()
            time_s = scene.capture_time_s if scene.capture_time_s is not None else time.monotonic()
            new_frame = scene.frameset_id != drawing.last_frameset_id
            # One atomic batch per update, so a browser never shows half a frame.
            with drawing.server.atomic():
                drawing.cameras.update(cameras, sensor_status)
                drawing.persons.update(scene.persons, time_s, new_frame)
                drawing.panel.update(scene, sensor_status)
            drawing.last_frameset_id = scene.frameset_id

    def _require(self) -> _Drawing:
        if self._drawing is None:
            raise RuntimeError("dashboard is not started")
        return self._drawing
