"""The live calibration job: an engine on its own thread, fed by the hub's frameset listener.

    run = CalibrationRun(1, hub.cameras, T_initial, settings)
    hub.add_frameset_listener(run.on_frameset)   # only enqueues, on the event loop
    run.start()                                  # thread: filter → associate → cycles
    run.state()                                  # CalibrationRunState snapshot (thread-safe)
    run.stop(); run.result_extrinsics()

`process(frameset)` runs the same work synchronously (benchmarks, tests).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Mapping
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel, Extrinsics
from api.rest import CalibrationRunState, CameraCalibrationState
from server.calibration.config import CalibrationSettings
from server.calibration.engine import CalibrationEngine, CycleStats
from server.fusion.types import Frameset
from server.logs import kv

log = logging.getLogger(__name__)

# Framesets waiting for the calibration thread; beyond this the oldest are dropped (a cycle can
# take longer than the frame period; calibration does not need every frameset).
INBOX_LEN: Final = 64
TERMINAL: Final = frozenset({"converged", "finished", "stopped", "failed", "applied"})


class RunNotReadyError(RuntimeError):
    """The run has no result to apply yet."""


class CalibrationRun:
    def __init__(
        self, run_id: int, cameras: Mapping[str, CameraModel], T_initial: Mapping[str, NDArray[np.float64]],
        settings: CalibrationSettings | None = None, reference_camera: str | None = None,
    ) -> None:
        self.run_id = run_id
        self.engine = CalibrationEngine(cameras, T_initial, settings, reference_camera)
        self.status = "running"
        self.error: str | None = None
        self.applied_version: int | None = None
        self.dropped_framesets = 0
        self._lock = threading.Lock()
        self._inbox: queue.Queue[Frameset] = queue.Queue(INBOX_LEN)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._revision = 0

    # feeding -----------------------------------------------------------------------------------
    def on_frameset(self, frameset: Frameset, cameras: Mapping[str, CameraModel]) -> None:
        """Hub frameset listener: enqueue only (runs on the event loop)."""
        if self.status != "running":
            return
        try:
            self._inbox.put_nowait(frameset)
        except queue.Full:
            self.dropped_framesets += 1
            try:
                self._inbox.get_nowait()
                self._inbox.put_nowait(frameset)
            except (queue.Empty, queue.Full):
                pass

    def process(self, frameset: Frameset) -> CycleStats | None:
        """Run one frameset through the engine now; updates the status (duration, convergence)."""
        with self._lock:
            if self.status != "running":
                return None
            stats = self.engine.add_frameset(frameset)
            s = self.engine.settings
            if s.auto_stop and self.engine.converged_at_s is not None:
                self.status = "converged"
            elif s.duration_s is not None and self.engine.elapsed_s >= s.duration_s:
                self.status = "finished"
            if self.status != "running":
                self.engine.finish()
            self._revision += 1
            return stats

    def finish(self) -> None:
        """End of the input (a replay or benchmark ran out of framesets): the final bundle adjustment."""
        with self._lock:
            self.engine.finish()
            self._revision += 1

    # thread ------------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name=f"calibration-run-{self.run_id}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set() and self.status == "running":
            try:
                frameset = self._inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.process(frameset)
            except Exception as exc:  # report, don't kill the server
                log.exception(kv("calibration_run_failed", run=self.run_id))
                with self._lock:
                    self.status, self.error = "failed", f"{type(exc).__name__}: {exc}"
                    self._revision += 1
        log.info(kv("calibration_run_ended", run=self.run_id, status=self.status,
                    cycles=len(self.engine.cycles)))

    def stop(self) -> None:
        """Stop taking framesets (the estimate so far stays available)."""
        with self._lock:
            if self.status == "running":
                self.status = "stopped"
                self._revision += 1
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(10.0)
        with self._lock:
            if self.status == "stopped":
                self.engine.finish()
                self._revision += 1

    @property
    def revision(self) -> int:
        """Increases with every processed frameset or status change (for progress streaming)."""
        return self._revision

    # results -----------------------------------------------------------------------------------
    def result_extrinsics(self) -> tuple[dict[str, Extrinsics], dict[str, str]]:
        """(extrinsics of the constrained cameras, {unconstrained camera: reason}).
        Raises RunNotReadyError before the first optimisation cycle."""
        with self._lock:
            if not self.engine.cycles:
                raise RunNotReadyError("no optimisation cycle has run yet (too few person hypotheses)")
            bad = self.engine.unconstrained()
            poses = self.engine.poses()
        return {sid: Extrinsics.from_matrix(T) for sid, T in poses.items() if sid not in bad}, bad

    def mark_applied(self, version: int) -> None:
        with self._lock:
            self.status, self.applied_version = "applied", version
            self._revision += 1

    def state(self) -> CalibrationRunState:
        with self._lock:
            e = self.engine
            bad = e.unconstrained()
            sig_m, sig_deg = e.sigma()
            cams = [
                CameraCalibrationState(
                    sensor_id=sid, extrinsics=Extrinsics.from_matrix(e.T_world_camera[i]),
                    sigma_position_m=float(sig_m[i]), sigma_rotation_deg=float(sig_deg[i]),
                    observations=int(e.observations[i]), constrained=sid not in bad, reason=bad.get(sid),
                )
                for i, sid in enumerate(e.camera_ids)
            ]
            last = e.cycles[-1] if e.cycles else None
            reproj = last.reproj_px_after if last is not None and np.isfinite(last.reproj_px_after) else None
            return CalibrationRunState(
                run_id=self.run_id, status=self.status, reference_camera=e.reference_camera,  # type: ignore[arg-type]
                elapsed_s=e.elapsed_s, framesets_seen=e.framesets_seen, framesets_used=e.framesets_used,
                hypotheses_total=e.queue.added_total, hypotheses_queued=len(e.queue),
                hypotheses_used=e.hypotheses_used, cycles=len(e.cycles),
                cycle_s=float(np.mean([c.wall_s for c in e.cycles])) if e.cycles else None,
                reprojection_px=reproj, converged=e.converged_at_s is not None,
                converged_after_s=e.converged_at_s, cameras=cams, unconstrained=bad,
                applied_version=self.applied_version, error=self.error,
            )


class RunRegistry:
    """The runs of one server process (in memory; applied results persist as calibration versions)."""

    def __init__(self) -> None:
        self._runs: dict[int, CalibrationRun] = {}
        self._next_id = 1
        self._lock = threading.Lock()

    def create(self, cameras: Mapping[str, CameraModel], T_initial: Mapping[str, NDArray[np.float64]],
               settings: CalibrationSettings, reference_camera: str | None) -> CalibrationRun:
        with self._lock:
            run = CalibrationRun(self._next_id, cameras, T_initial, settings, reference_camera)
            self._runs[run.run_id] = run
            self._next_id += 1
            return run

    def get(self, run_id: int) -> CalibrationRun | None:
        return self._runs.get(run_id)

    def all(self) -> list[CalibrationRun]:
        return list(self._runs.values())

    def running(self) -> CalibrationRun | None:
        return next((r for r in self._runs.values() if r.status == "running"), None)
