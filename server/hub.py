"""The hub: live sessions, per-sensor stats, time sync, camera models and the pipeline loop.

Everything here runs on the event loop except the pipeline (server/worker.py), whose results come
back through `call_soon_threadsafe`. Store reads happen in `reload_cameras` (at start and whenever
cameras or calibrations change).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from sqlalchemy.orm import Session, sessionmaker

from api.camera import CameraModel
from api.messages import (
    Capability,
    Encoding,
    Feedback,
    FeedbackGains,
    Notice,
    Percepts,
    SemanticCloud,
    SensorKind,
    SensorStatus,
    _Msg,
)
from api.rest import CalibrationRunState, SceneState, SensorInfo
from server.auth import SensorTokenCache
from server.fusion.types import Frameset, FusionOutput, Pipeline, View
from server.ingest.framesets import FrameSync
from server.ingest.stats import SensorStats
from server.logs import kv
from server.mapping.service import MappingService
from server.metrics import HubMetrics
from server.scene_log import SceneLog
from server.settings import Settings
from server.store.calibrations import active_extrinsics
from server.store.cameras import camera_infos
from server.store.db import session_scope
from server.store.sensors import list_sensors
from server.worker import Job, PipelineWorker

log = logging.getLogger(__name__)


FramesetListener = Callable[[Frameset, Mapping[str, CameraModel]], None]


def _timing(output: FusionOutput) -> dict[str, float | None]:
    """The pipeline's wall and thread-CPU time for the scene (CPU None where the pipeline did not measure it)."""
    return {"fusion_ms": output.fusion_ms, "fusion_cpu_ms": output.fusion_cpu_ms or None}


class SensorLink(Protocol):
    """What the hub needs of a connected sensor session."""

    def send(self, message: _Msg) -> None: ...
    def close(self, reason: str) -> None: ...
    @property
    def dropped_total(self) -> int: ...


class Hub:
    def __init__(self, settings: Settings, session_factory: sessionmaker[Session],
                 pipeline: Pipeline) -> None:
        self.settings = settings
        self.session_factory = session_factory
        self.token_cache = SensorTokenCache()
        self.sync = FrameSync(settings.frameset_window_s, settings.frameset_max_wait_s,
                              settings.sensor_active_timeout_s)
        self.started_at_s = time.time()
        self.scene = SceneState(frameset_id=-1, capture_time_s=None, persons=[])
        self.fusion_ms: float | None = None
        self.cameras: dict[str, CameraModel] = {}
        self.calibration_version: int | None = None
        self._links: dict[str, SensorLink] = {}
        self._stats: dict[str, SensorStats] = {}
        self._delay_s: dict[str, float] = {}
        self._worker = PipelineWorker(pipeline, self._from_worker, settings.pipeline_queue_len)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._deadline: asyncio.TimerHandle | None = None  # poll when the open frameset times out
        self._deadline_s: float | None = None
        self._scene_log = SceneLog(settings.scene_log_path) if settings.scene_log_path else None
        self._dashboard: Any = None
        self._feeder: Any = None
        self._frameset_listeners: list[FramesetListener] = []
        self.mapping = MappingService(session_factory=session_factory, queue_len=settings.map_queue_len,
                                      autosave_s=settings.map_autosave_s, cameras=lambda: self.cameras)
        # Pipelines with an occlusion hook (server.fusion.feedback.OcclusionTest) test against the map.
        if getattr(pipeline, "occlusion", False) is None:
            pipeline.occlusion = self.mapping.occlusion  # type: ignore[attr-defined]
        self.metrics = HubMetrics()
        # Switchable at run time (3D view control); starts from the setting.
        self.feedback_enabled = settings.feedback_enabled
        # The sensors' feedback fusion gains once an operator set them (3D view); None: each sensor
        # keeps its own configuration. Sent to every sensor on change and to each on connect.
        self.feedback_gains: FeedbackGains | None = None
        # Each sensor's latest percepts and feedback, for the 3D view's per-sensor 2D panel.
        self._latest_percepts: dict[str, Percepts] = {}
        self._latest_feedback: dict[str, Feedback] = {}

    # lifecycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self.reload_cameras()
        await asyncio.to_thread(self.mapping.start)
        self._worker.start()
        self._ticker = asyncio.create_task(self._tick(), name="frameset-ticker")
        if self.settings.dashboard_port:
            self._start_dashboard()
        log.info(kv("hub_started", cameras=len(self.cameras), calibration=self.calibration_version))

    async def stop(self) -> None:
        for sid, link in list(self._links.items()):
            link.close("server shutting down")
            self._links.pop(sid, None)
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
        if self._deadline is not None:
            self._deadline.cancel()
        await asyncio.to_thread(self._worker.stop)
        await asyncio.to_thread(self.mapping.stop)
        if self._feeder is not None:
            await asyncio.to_thread(self._feeder.stop)
            self._dashboard.stop()
        if self._scene_log is not None:
            self._scene_log.close()
        log.info(kv("hub_stopped", processed=self._worker.processed_total,
                    dropped=self._worker.dropped_total))

    # sessions ----------------------------------------------------------------------------------
    def attach(self, sensor_id: str, link: SensorLink, encoding: Encoding,
               capabilities: list[Capability]) -> None:
        """Register a live session; an older session of the same sensor is closed (it reconnected)."""
        old = self._links.get(sensor_id)
        if old is not None and old is not link:
            old.close("replaced by a new connection")
        self._links[sensor_id] = link
        stats = self.stats(sensor_id)
        stats.connected = True
        stats.encoding, stats.capabilities = encoding, list(capabilities)
        self.sync.expect(sensor_id, time.time())
        if self.feedback_gains is not None:  # attach runs after the HelloAck went out
            link.send(self.feedback_gains)
        log.info(kv("sensor_connected", sensor=sensor_id))

    def detach(self, sensor_id: str, link: SensorLink) -> None:
        if self._links.get(sensor_id) is not link:
            return
        del self._links[sensor_id]
        stats = self.stats(sensor_id)
        stats.connected = False
        stats.dropped_total += link.dropped_total
        self._submit(self.sync.remove_sensor(sensor_id, time.time()))
        log.info(kv("sensor_disconnected", sensor=sensor_id))

    def stats(self, sensor_id: str) -> SensorStats:
        return self._stats.setdefault(sensor_id, SensorStats())

    @property
    def connected_count(self) -> int:
        return len(self._links)

    # ingest ------------------------------------------------------------------------------------
    def on_percepts(self, sensor_id: str, percepts: Percepts, n_bytes: int, now_s: float) -> int | None:
        """Take one sensor's percepts; returns the frameset id they joined (None: late, dropped)."""
        self.stats(sensor_id).on_percepts(len(percepts.persons), n_bytes, percepts.capture_time_s, now_s)
        self._latest_percepts[sensor_id] = percepts
        if percepts.feedback_delay_s > 0:
            self._delay_s[sensor_id] = percepts.feedback_delay_s
        added = self.sync.add(View(sensor_id, percepts, now_s), now_s)
        if added.frameset_id is None:
            self.stats(sensor_id).dropped_total += 1
        self._submit(added.emitted)
        return added.frameset_id

    def on_cloud(self, sensor_id: str, cloud: SemanticCloud) -> bool:
        """Hand a semantic cloud to the mapper (its own thread); False when the sensor has no pose."""
        camera = self.cameras.get(sensor_id)
        if camera is None:
            self.stats(sensor_id).dropped_total += 1
            return False
        self.mapping.submit(cloud, camera.T_world_camera)
        return True

    def on_status(self, sensor_id: str, status: SensorStatus) -> None:
        stats = self.stats(sensor_id)
        stats.fps_reported = status.fps
        stats.feedback_delay_s = status.feedback_delay_s
        stats.sensor_latency_ms = status.latency_ms
        stats.sensor_dropped_frames = status.dropped_frames
        if status.feedback_delay_s > 0:
            self._delay_s[sensor_id] = status.feedback_delay_s

    def on_error(self, sensor_id: str, text: str) -> None:
        self.stats(sensor_id).on_error(text)

    def on_sent(self, sensor_id: str, n_bytes: int, message: _Msg) -> None:
        now_s = time.time()
        latency_s = now_s - message.source_capture_time_s if isinstance(message, Feedback) else None
        self.stats(sensor_id).on_sent(n_bytes, latency_s, now_s)
        if latency_s is not None:
            self.metrics.feedback_latency_s.observe(latency_s)

    # cameras -----------------------------------------------------------------------------------
    def reload_cameras(self) -> None:
        """Rebuild camera models from the store (intrinsics + active calibration, else the guess).
        Cameras without intrinsics or any pose are left out until they have both."""
        with session_scope(self.session_factory) as session:
            version, _ = active_extrinsics(session)
            infos = camera_infos(session)
        self.calibration_version = version
        self.cameras = {
            info.sensor_id: CameraModel(info.intrinsics, info.extrinsics.matrix())
            for info in infos if info.intrinsics is not None and info.extrinsics is not None
        }

    def broadcast(self, message: _Msg) -> None:
        for link in self._links.values():
            link.send(message)

    def set_feedback_gains(self, alpha: float, beta: float) -> FeedbackGains:
        """Have every sensor (now and on later connects) fuse feedback with gains α, β; raises
        pydantic.ValidationError unless α, β ≥ 0 and α+β < 1. Call on the event loop."""
        self.feedback_gains = FeedbackGains(alpha=alpha, beta=beta, enabled=self.feedback_enabled)
        self.broadcast(self.feedback_gains)
        log.info(kv("feedback_gains_set", alpha=alpha, beta=beta, sensors=len(self._links)))
        return self.feedback_gains

    def set_feedback_enabled(self, enabled: bool) -> None:
        """Switch feedback on or off; once gains were set, sensors are told too. Call on the event loop."""
        self.feedback_enabled = enabled
        if self.feedback_gains is not None and self.feedback_gains.enabled != enabled:
            self.feedback_gains = self.feedback_gains.model_copy(update={"enabled": enabled})
            self.broadcast(self.feedback_gains)

    def running_calibration(self) -> CalibrationRunState | None:
        """The state of the calibration run now running (it is a frameset listener), else None.
        Safe from any thread, the event loop too: a copy of the run's latest snapshot (the engine
        solves in the run's child process)."""
        from server.calibration.run import CalibrationRun

        for listener in list(self._frameset_listeners):
            run = getattr(listener, "__self__", None)
            if isinstance(run, CalibrationRun) and run.status == "running":
                return run.state()
        return None

    def calibration_changed(self) -> None:
        self.reload_cameras()
        self.broadcast(Notice(text="calibration changed", calibration_version=self.calibration_version))
        log.info(kv("calibration_changed", version=self.calibration_version))

    # views ---------------------------------------------------------------------------------------
    def sensor_infos(self, session: Session) -> list[SensorInfo]:
        now_s = time.time()
        out = []
        for row in list_sensors(session):
            stats = self.stats(row.id)
            info = stats.info(row.id, SensorKind(row.kind), now_s)
            link = self._links.get(row.id)
            live_dropped = link.dropped_total if link is not None else 0
            out.append(info.model_copy(update={"dropped_total": info.dropped_total + live_dropped}))
        return out

    def pipeline_delay_s(self, sensor_id: str) -> float:
        return self._delay_s.get(sensor_id, self.settings.default_pipeline_delay_s)

    # pipeline loop -------------------------------------------------------------------------------
    def add_frameset_listener(self, listener: FramesetListener) -> None:
        """Also hand every emitted frameset (and the cameras it was fused with) to `listener`.

        Called on the event loop: a listener must only enqueue (e.g. a calibration run's queue).
        """
        self._frameset_listeners.append(listener)

    def remove_frameset_listener(self, listener: FramesetListener) -> None:
        with contextlib.suppress(ValueError):
            self._frameset_listeners.remove(listener)

    def _submit(self, framesets: list[Frameset]) -> None:
        for fs in framesets:
            for listener in list(self._frameset_listeners):
                try:
                    listener(fs, self.cameras)
                except Exception:  # a listener bug must not stop fusion
                    log.exception(kv("frameset_listener_failed", frameset_id=fs.frameset_id))
            delays = {sid: self.pipeline_delay_s(sid) for sid in fs.views}
            self._worker.submit(Job(fs, dict(self.cameras), delays))
        self._arm_deadline()

    def _start_dashboard(self) -> None:
        from server.dashboard import Dashboard, DashboardFeeder
        from server.dashboard.controls import RestControls

        loop = self._loop

        def on_loop(fn: Callable[..., object], *args: object) -> None:
            # Controls act from viser's threads; sending to sensors belongs on the event loop.
            if loop is not None and not loop.is_closed():
                with contextlib.suppress(RuntimeError):  # loop closing during shutdown
                    loop.call_soon_threadsafe(fn, *args)

        def set_feedback(enabled: bool) -> None:
            self.feedback_enabled = enabled  # a plain attribute swap: takes effect at once
            on_loop(self.set_feedback_enabled, enabled)

        def get_gains() -> tuple[float, float] | None:
            gains = self.feedback_gains
            return None if gains is None else (gains.alpha, gains.beta)

        def set_gains(alpha: float, beta: float) -> None:
            FeedbackGains(alpha=alpha, beta=beta)  # refuse bad gains in the caller's thread
            on_loop(self.set_feedback_gains, alpha, beta)

        controls = RestControls(f"http://{self.settings.host}:{self.settings.port}",
                                self.settings.admin_token or "", lambda: self.feedback_enabled, set_feedback,
                                get_gains=get_gains, set_gains=set_gains)
        self._dashboard = Dashboard(self.settings.dashboard_host, self.settings.dashboard_port,
                                    controls=controls, record_dir=self.settings.data_dir / "recordings",
                                    map_source=self.mapping, calibration_source=self.running_calibration)
        self._dashboard.start()
        self._feeder = DashboardFeeder(self._dashboard, max_rate_hz=self.settings.dashboard_rate_hz)
        self._feeder.start()
        log.info(kv("dashboard_started", url=self._dashboard.url))

    @property
    def dashboard_url(self) -> str | None:
        """The 3D view's URL while it runs."""
        return self._dashboard.url if self._dashboard is not None else None

    @property
    def viewer_connections(self) -> int:
        """Browsers connected to the 3D view."""
        return self._dashboard.client_count if self._dashboard is not None else 0

    @property
    def pipeline_dropped_total(self) -> int:
        return self._worker.dropped_total

    def camera_status(self, now_s: float) -> dict[str, str]:
        """live / stale / error / offline per camera, for the 3D view."""
        out = {}
        for sid in self.cameras:
            stats = self._stats.get(sid)
            if stats is None or not stats.connected:
                out[sid] = "offline"
            elif stats.percepts.rate(now_s) > 0:
                out[sid] = "live"
            else:
                out[sid] = "error" if stats.last_error else "stale"
        return out

    def _from_worker(self, output: FusionOutput) -> None:
        # The feedback goes to the loop first: the scene log's serialisation and flush are not in
        # the sensors' round trip.
        if self._loop is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):  # loop closing during shutdown
                self._loop.call_soon_threadsafe(self._deliver, output)
        if self._scene_log is not None:
            self._scene_log.write(output.scene.model_copy(update=_timing(output)))

    def _deliver(self, output: FusionOutput) -> None:
        # Feedback first: it is what the sensors' latency waits for; the rest is bookkeeping.
        if self.feedback_enabled:
            for sid, feedback in output.feedback.items():
                link = self._links.get(sid)
                if link is not None:
                    link.send(feedback)
        self.scene = output.scene.model_copy(update=_timing(output))
        self.fusion_ms = output.fusion_ms
        self.metrics.fusion_s.observe(output.fusion_ms / 1e3)
        self._latest_feedback.update(output.feedback)
        if self._feeder is not None:
            # Fresh dict copies: the feeder reads them later on its own thread.
            self._feeder.submit(dict(self.cameras), self.scene, self.camera_status(time.time()),
                                dict(self._latest_percepts), dict(self._latest_feedback))

    def _arm_deadline(self) -> None:
        """Poll the sync exactly when its open frameset times out. (A fixed tick of max_wait/4 added
        up to 7.5 ms to every frameset that waited for a missing view.)"""
        deadline_s = self.sync.deadline_s()
        if deadline_s == self._deadline_s:
            return
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None
        self._deadline_s = deadline_s
        if deadline_s is not None and self._loop is not None and not self._loop.is_closed():
            self._deadline = self._loop.call_later(max(0.0, deadline_s - time.time()), self._on_deadline)

    def _on_deadline(self) -> None:
        self._deadline, self._deadline_s = None, None
        self._submit(self.sync.poll(time.time()))  # re-arms for whatever is open next

    async def _tick(self) -> None:
        # A safety net only: the deadline timer emits timed-out framesets on time; this catches a
        # sensor going inactive while nothing else happens.
        while True:
            await asyncio.sleep(self.settings.frameset_max_wait_s)
            self._submit(self.sync.poll(time.time()))
