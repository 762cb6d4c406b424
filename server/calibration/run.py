"""The live calibration job: an engine in a child process, fed by the hub's frameset listener.

    run = CalibrationRun(1, hub.cameras, T_initial, settings)
    hub.add_frameset_listener(run.on_frameset)   # only enqueues, on the event loop
    run.start()                                  # child process: filter → associate → cycles
    run.state()                                  # CalibrationRunState of the latest snapshot
    run.stop(); run.result_extrinsics()          # stop: the child's bundle adjustment (blocks)

GTSAM holds the GIL while it solves, so the engine must not share the server's interpreter: a
forwarding thread sends framesets to the child (server.calibration.process) and keeps the latest
snapshot it sends back; state() and result_extrinsics() copy that snapshot under a lock that is
never held during a solve.

`process(frameset)` runs the same work synchronously in this process (benchmarks, tests, the child).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel, Extrinsics
from api.rest import CalibrationRunState, CameraCalibrationState, CameraInfo
from server.calibration.config import CalibrationSettings
from server.calibration.coverage import coverage_advice
from server.calibration.engine import CalibrationEngine, CycleStats
from server.calibration.process import CONTEXT, RunSnapshot, child_main
from server.fusion.types import Frameset
from server.logs import kv
from server.store.runs import RunRecord, RunStore

log = logging.getLogger(__name__)

# Framesets waiting for the calibration process; beyond this the oldest are dropped (a cycle can
# take longer than the frame period; calibration does not need every frameset).
INBOX_LEN: Final = 64
TERMINAL: Final = frozenset({"converged", "finished", "stopped", "failed", "applied"})
POLL_S: Final = 0.1
# stop() waits this long for the child's final bundle adjustment (10-230 s in the benchmark's runs) before it
# kills the child; the run is then stopped with the online estimate of its last snapshot, says so in
# its error, and can still be applied, as when the final bundle adjustment raises.
STOP_TIMEOUT_S: Final = 900.0
# The child answers every frameset: a cycle in under 1 s, a periodic solve over the archive in 26-87 s
# (measured), and the last frameset of a run that ends by itself (duration, convergence) after that
# periodic solve, resections and the end solve (10-230 s). The clock starts again when the child is
# ready, so its start (imports) does not count. One that has not answered after this long is taken
# for hung: it is killed and the run stops with the online estimate of its last snapshot, as when
# stop() gives up. Twice stop()'s limit: nobody waits on this one, a user can stop the run sooner, and
# killing a slow but sound end solve loses its result.
ANSWER_TIMEOUT_S: Final = 2 * STOP_TIMEOUT_S
JOIN_S: Final = 10.0
# A step of the child (a frameset's cycle, or the stop's end solve) that has taken longer than this is
# reported as solving (CalibrationRunState.solving_s: a cycle takes under 1 s, a bundle adjustment tens
# of seconds), and while it lasts the run's revision moves on every SOLVING_TICK_S for the progress stream.
SOLVING_AFTER_S: Final = 2.0
SOLVING_TICK_S: Final = 1.0
# A running run's progress is written to the store at most this often (its ends always): a server that
# dies keeps the run's last state, and one restarted keeps its runs and their ids.
PERSIST_EVERY_S: Final = 2.0


class RunNotReadyError(RuntimeError):
    """The run has no result to apply yet."""


class CalibrationRun:
    def __init__(
        self, run_id: int, cameras: Mapping[str, CameraModel], T_initial: Mapping[str, NDArray[np.float64]],
        settings: CalibrationSettings | None = None, reference_camera: str | None = None,
        engine_factory: Callable[..., Any] = CalibrationEngine,
        persist: Callable[[RunRecord], None] | None = None, answer_timeout_s: float = ANSWER_TIMEOUT_S,
    ) -> None:
        self.run_id = run_id
        self._answer_timeout_s = answer_timeout_s
        # Here for process() and the state before the child's first snapshot; a started run's
        # engine is the child's (built from the same arguments, so it starts identical).
        self.engine = engine_factory(cameras, T_initial, settings, reference_camera)
        self._child_args = (run_id, dict(cameras), dict(T_initial), settings, reference_camera, engine_factory)
        self.status = "running"
        self.error: str | None = None
        self.applied_version: int | None = None
        self.dropped_framesets = 0
        self.child_pid: int | None = None  # pid the child reports (the engine's process)
        self._lock = threading.Lock()
        self._inbox: queue.Queue[Frameset] = queue.Queue(INBOX_LEN)
        self._accepting = True
        self._closing = False  # close(): the child's end is a shutdown, not a failure
        self._abandoned: str | None = None  # stop() or the answer timeout gave up: why the online estimate stands
        self._terminated_at: float | None = None  # the child's first SIGTERM (SIGKILL follows JOIN_S later)
        self._abandon_done = False  # the run ended so (_end_abandoned)
        self._stop = threading.Event()
        self._ended = threading.Event()  # the forwarder is done (final snapshot, or the child died)
        self._final_received = False  # the child sent its final snapshot (the run ended as it should)
        self._forwarder: threading.Thread | None = None
        self._child: Any = None  # multiprocessing (spawn) Process
        self._snapshot: RunSnapshot | None = None
        # When the child was handed its outstanding frameset or the stop (or, if later, became ready: its
        # start is neither an answer's wait nor a solve); None while it has nothing. Monotonic.
        self._busy_since: float | None = None
        self._revision = 0
        self._persist = persist
        self._persist_lock = threading.Lock()  # records are written in the order they are taken
        self._persisted_at = -float("inf")
        # The final bundle adjustment ran, raised or was given up on (the online estimate stands), or the
        # run was applied: a restarted server can still apply the run.
        self._ended_properly = False

    # feeding -----------------------------------------------------------------------------------
    def on_frameset(self, frameset: Frameset, cameras: Mapping[str, CameraModel]) -> None:
        """Hub frameset listener: enqueue only (runs on the event loop)."""
        if self.status != "running" or not self._accepting:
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
                self._finish_engine()
            self._revision += 1
        self._save()
        return stats

    def finish(self) -> None:
        """End of the input (a replay or benchmark ran out of framesets): the final bundle adjustment."""
        with self._lock:
            self._finish_engine()
            self._revision += 1
        self._save()

    def _finish_engine(self) -> None:
        """The final bundle adjustment (lock held). If it fails, the run keeps its status and the online
        filter's poses, and says why in `error`: a converged run is not turned into a failed one."""
        self._ended_properly = True  # the bundle adjustment's own failure still leaves a result
        try:
            self.engine.finish()
        except Exception as exc:
            log.exception(kv("calibration_bundle_failed", run=self.run_id))
            self.error = f"final bundle adjustment failed, the online estimate stands: {type(exc).__name__}: {exc}"

    # child process -----------------------------------------------------------------------------
    def start(self) -> None:
        """Start the child that owns the live engine, and the thread that feeds it."""
        parent_conn, child_conn = CONTEXT.Pipe(duplex=True)
        self._child = CONTEXT.Process(target=child_main, args=(child_conn, *self._child_args),
                                      name=f"calibration-run-{self.run_id}", daemon=True)
        self._child.start()
        child_conn.close()  # ours is closed: the child's death shows as EOF on parent_conn
        self._forwarder = threading.Thread(target=self._forward, args=(parent_conn,),
                                           name=f"calibration-run-{self.run_id}", daemon=True)
        self._forwarder.start()
        self._save()

    def _forward(self, conn: Any) -> None:
        outstanding = False  # a frameset is with the child (one at a time: the inbox drops meanwhile)
        killed = False
        stop_sent = False
        ticked_at = 0.0  # the last revision move for a long step
        try:
            while True:
                now = time.monotonic()
                busy_s = now - self._busy_since if self._busy_since is not None else 0.0
                if busy_s > SOLVING_AFTER_S and now - ticked_at > SOLVING_TICK_S:
                    with self._lock:
                        self._revision += 1  # solving_s has moved: the progress stream sends it
                    ticked_at = now
                if (outstanding and self._abandoned is None and busy_s > self._answer_timeout_s
                        and not conn.poll(0)):
                    self._give_up(f"the calibration process did not answer within {self._answer_timeout_s:g} s "
                                  "(a solve or the final bundle adjustment hung), the online estimate stands")
                if (self._terminated_at is not None and not killed and now - self._terminated_at > JOIN_S
                        and self._child.is_alive()):
                    self._child.kill()  # SIGTERM did not end it (e.g. ignored): the EOF below still comes
                    killed = True
                if self._stop.is_set() and not stop_sent and not outstanding:
                    conn.send(("stop",))
                    stop_sent = True
                    self._busy_since = time.monotonic()
                waiting = outstanding or stop_sent
                if not waiting:
                    try:
                        conn.send(("frameset", self._inbox.get(timeout=POLL_S)))
                        outstanding = waiting = True
                        self._busy_since = time.monotonic()
                    except queue.Empty:
                        pass
                if conn.poll(POLL_S if waiting else 0):
                    kind, snapshot = conn.recv()
                    if kind == "ready" and outstanding:  # the child's start is not an answer's wait, nor a solve
                        self._busy_since = time.monotonic()
                    elif kind == "snapshot":
                        self._busy_since = None
                    if kind == "final":
                        with self._lock:
                            self._ended_properly = self._final_received = True
                    self._take(snapshot)
                    if kind == "final":
                        break
                    outstanding = outstanding and kind != "snapshot"
                elif not self._child.is_alive() and not conn.poll(0):
                    raise EOFError
        except (EOFError, OSError) as exc:
            self._child.join(JOIN_S)
            if self._abandoned is not None:  # stop() or the answer timeout gave up on the child
                self._end_abandoned()
            elif self._closing:
                self._end("stopped", "the server shut down before the run ended")
            else:
                self._fail(f"calibration process ended unexpectedly (exit code {self._child.exitcode}): "
                           f"{type(exc).__name__}")
        except Exception as exc:  # e.g. a frameset that does not pickle: fail the run, not the server
            log.exception(kv("calibration_forwarder_failed", run=self.run_id))
            self._fail(f"forwarding to the calibration process failed: {type(exc).__name__}: {exc}")
        finally:
            self._busy_since = None
            conn.close()
            self._ended.set()
        self._child.join(JOIN_S)
        if self._child.is_alive():
            self._child.terminate()
            self._child.join(JOIN_S)
        log.info(kv("calibration_run_ended", run=self.run_id, status=self.status, pid=self.child_pid,
                    cycles=self._snapshot.state.cycles if self._snapshot else 0))

    def _take(self, snapshot: RunSnapshot) -> None:
        with self._lock:
            self._snapshot = snapshot
            self.child_pid = snapshot.pid
            # A snapshot still in the pipe when an abandoned run ended does not make it running again;
            # the final one (the bundle adjustment did end after all) does replace that end.
            late = self._abandon_done and not self._final_received
            if self.status != "applied" and not late:
                self.status, self.error = snapshot.state.status, snapshot.state.error
            self._revision += 1
        self._save()

    def _fail(self, reason: str) -> None:
        log.error(kv("calibration_run_failed", run=self.run_id, reason=reason))
        self._end("failed", reason)

    def _end(self, status: str, reason: str) -> None:
        with self._lock:
            if self.status != "applied":
                self.status, self.error = status, reason
            self._revision += 1
        self._save()

    def _save(self) -> None:
        """Write the run's record to the store: its ends always, its progress at most every PERSIST_EVERY_S.
        A store that fails is logged; the run goes on."""
        if self._persist is None:
            return
        with self._persist_lock:
            with self._lock:
                status, ended = self.status, self._ended_properly
            now = time.monotonic()
            if status == "running" and now - self._persisted_at < PERSIST_EVERY_S:
                return
            snapshot = self._latest()
            try:
                state = self.state().model_copy(update={"solving_s": None})  # a live figure, not a record's
                self._persist(RunRecord(state, snapshot.poses_world_camera, dict(snapshot.unconstrained),
                                        ended=ended))
                self._persisted_at = now
            except Exception:
                log.exception(kv("calibration_run_persist_failed", run=self.run_id))

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Stop taking framesets and run the final bundle adjustment; returns when it is done, the
        child failed, or timeout_s passed (the child is then killed and the online estimate stands,
        see STOP_TIMEOUT_S; the forwarder also gives up by itself on a child that answers no frameset
        within the answer timeout). Blocks: call it off the event loop."""
        self._accepting = False
        if self._child is None:  # never started: in this process
            with self._lock:
                if self.status == "running":
                    self.status = "stopped"
                    self._finish_engine()
                    self._revision += 1
            self._save()
            return
        self._stop.set()
        if not self._ended.wait(timeout_s):
            self._give_up(f"the final bundle adjustment did not end within {timeout_s:g} s, "
                          "the online estimate stands")
            if not self._ended.wait(JOIN_S) and not self._final_received:
                self._end_abandoned()

    def _give_up(self, reason: str) -> None:
        """Abandon the child (stop() or the answer timeout): terminate it; the forwarder sees its pipe close
        and ends the run stopped with the online estimate (_end_abandoned)."""
        if self._abandoned is None:
            self._abandoned = reason
        self._terminate()

    def _terminate(self) -> None:
        """SIGTERM the child; the forwarder SIGKILLs it if it is still alive JOIN_S after the first one."""
        if self._terminated_at is None:
            self._terminated_at = time.monotonic()
        self._child.terminate()

    def _end_abandoned(self) -> None:
        """The run stopped with its online estimate (stop() gave up on the final bundle adjustment, or the
        child did not answer a frameset within the answer timeout), once; a final snapshot that came after
        all, or an earlier end, stands."""
        with self._lock:
            if self._final_received or self._abandon_done or self.status != "running":
                return
            self._abandon_done = True
            self._ended_properly = True  # like a final bundle adjustment that raised: the online estimate stands
        log.warning(kv("calibration_bundle_abandoned", run=self.run_id, reason=self._abandoned))
        self._end("stopped", self._abandoned or "")

    def close(self) -> None:
        """Server shutdown: end the child now (no bundle adjustment)."""
        self._accepting = False
        if self._child is None:
            return
        self._closing = True
        self._stop.set()
        if self._child.is_alive():
            self._terminate()
        # The forwarder thread reaps the child; joined from two threads at once, the one whose
        # waitpid comes second gets ECHILD and multiprocessing then takes the child for alive.
        if self._forwarder is not None:
            self._forwarder.join(2 * JOIN_S)
        self._child.join(JOIN_S)  # after the forwarder: no second waitpid at the same time

    @property
    def revision(self) -> int:
        """Increases with every snapshot or status change (for progress streaming)."""
        return self._revision

    # results -----------------------------------------------------------------------------------
    def result_extrinsics(self) -> tuple[dict[str, Extrinsics], dict[str, str]]:
        """(extrinsics of the constrained cameras, {unconstrained camera: reason}).
        Raises RunNotReadyError before the first optimisation cycle."""
        snapshot = self._latest()
        return result_of(snapshot.state, snapshot.poses_world_camera, snapshot.unconstrained)

    def applied_record(self, version: int) -> RunRecord:
        """The run's record once applied as `version`: apply stores it in the transaction that stores the
        version, so a restart never finds a run applied without its version, or applicable twice."""
        snapshot = self._latest()
        return applied_record(self.state(), snapshot.poses_world_camera, snapshot.unconstrained, version)

    def mark_applied(self, version: int) -> None:
        with self._lock:
            self.status, self.applied_version = "applied", version
            self._ended_properly = True
            self._revision += 1
        self._save()

    def state(self) -> CalibrationRunState:
        snapshot = self._latest()
        busy_since = self._busy_since
        with self._lock:
            update = {"status": self.status, "error": self.error, "applied_version": self.applied_version}
        if busy_since is not None and update["status"] == "running":
            solving_s = time.monotonic() - busy_since
            update["solving_s"] = solving_s if solving_s > SOLVING_AFTER_S else None
        return snapshot.state.model_copy(update=update)

    def _latest(self) -> RunSnapshot:
        with self._lock:
            latest = self._snapshot
        return latest if latest is not None else self.snapshot()

    def snapshot(self) -> RunSnapshot:
        """The state of this process's engine (in-process runs, the child, before the first snapshot)."""
        with self._lock:
            e = self.engine
            bad = e.unconstrained()
            sig_m, sig_deg = e.sigma()
            factors = e.solve_factors()
            resected = Counter(r.camera_id for r in e.resections)
            coverage = e.image_coverage()
            cams = [
                CameraCalibrationState(
                    sensor_id=sid, extrinsics=Extrinsics.from_matrix(e.T_world_camera[i]),
                    sigma_position_m=float(sig_m[i]), sigma_rotation_deg=float(sig_deg[i]),
                    observations=int(e.observations[i]),
                    solve_observations=None if factors is None else int(factors[i]),
                    resections=resected[sid], constrained=sid not in bad,
                    reason=bad.get(sid),
                    image_coverage=float(coverage[i]) if np.isfinite(coverage[i]) else None,
                    # the reference's pose is given, not fitted: no advice for it
                    advice=coverage_advice(float(coverage[i])) if sid not in bad and i != e.ref_index else None,
                )
                for i, sid in enumerate(e.camera_ids)
            ]
            last = e.cycles[-1] if e.cycles else None
            reproj = last.reproj_px_after if last is not None and np.isfinite(last.reproj_px_after) else None
            state = CalibrationRunState(
                run_id=self.run_id, status=self.status, reference_camera=e.reference_camera,  # type: ignore[arg-type]
                elapsed_s=e.elapsed_s, framesets_seen=e.framesets_seen, framesets_used=e.framesets_used,
                hypotheses_total=e.queue.added_total, hypotheses_queued=len(e.queue),
                hypotheses_used=e.hypotheses_used, cycles=len(e.cycles),
                cycle_s=float(np.mean([c.wall_s for c in e.cycles])) if e.cycles else None,
                reprojection_px=reproj, converged=e.converged_at_s is not None,
                converged_after_s=e.converged_at_s, cameras=cams, unconstrained=bad,
                applied_version=self.applied_version, error=self.error,
            )
            poses = e.poses() if e.cycles else {}
            return RunSnapshot(state=state, poses_world_camera=poses, unconstrained=dict(bad), pid=os.getpid())


def run_cameras(
    infos: list[CameraInfo], supplied: Mapping[str, Extrinsics] | None
) -> tuple[dict[str, CameraModel], dict[str, NDArray[np.float64]]]:
    """The cameras a run calibrates and their initial guess: every stored camera with intrinsics, from
    the supplied pose, else its active one (calibration, else guess). A camera with neither is left out.
    Raises ValueError naming the supplied camera that is not registered or has no intrinsics, and,
    with fewer than 2 cameras, the ones left out and why."""
    by_id = {info.sensor_id: info for info in infos}
    supplied = supplied or {}
    for sid in supplied:
        if sid not in by_id:
            raise ValueError(f"initial_extrinsics: {sid!r} is not a registered camera")
        if by_id[sid].intrinsics is None:
            raise ValueError(f"initial_extrinsics: camera {sid!r} has no intrinsics yet (its sensor's hello, "
                             f"PUT /cameras/{sid} or a camera file import sets them)")
    cameras: dict[str, CameraModel] = {}
    initial: dict[str, NDArray[np.float64]] = {}
    for info in infos:
        pose = supplied.get(info.sensor_id, info.extrinsics)
        if info.intrinsics is None or pose is None:
            continue
        cameras[info.sensor_id] = CameraModel(info.intrinsics, pose.matrix())
        initial[info.sensor_id] = pose.matrix()
    if len(cameras) < 2:
        no_intr = sorted(i.sensor_id for i in infos if i.intrinsics is None)
        no_pose = sorted(i.sensor_id for i in infos if i.intrinsics is not None and i.sensor_id not in cameras)
        raise ValueError(
            f"calibration needs at least 2 cameras with intrinsics and a pose, got {len(cameras)}"
            + (f"; without intrinsics: {no_intr}" if no_intr else "")
            + (f"; without any pose (give one in initial_extrinsics): {no_pose}" if no_pose else ""))
    return cameras, initial


def result_of(
    state: CalibrationRunState, poses_world_camera: Mapping[str, NDArray[np.float64]],
    unconstrained: Mapping[str, str],
) -> tuple[dict[str, Extrinsics], dict[str, str]]:
    """A run's result: (extrinsics of its constrained cameras, {unconstrained camera: reason}).
    Raises RunNotReadyError before the first optimisation cycle."""
    if state.cycles == 0:
        raise RunNotReadyError("no optimisation cycle has run yet (too few person hypotheses)")
    return {sid: Extrinsics.from_matrix(T) for sid, T in poses_world_camera.items()
            if sid not in unconstrained}, dict(unconstrained)


def applied_record(
    state: CalibrationRunState, poses_world_camera: Mapping[str, NDArray[np.float64]],
    unconstrained: Mapping[str, str], version: int,
) -> RunRecord:
    """The record of a run applied as calibration `version`."""
    applied = state.model_copy(update={"status": "applied", "applied_version": version})
    return RunRecord(applied, dict(poses_world_camera), dict(unconstrained), ended=True)


class StoredRun:
    """A run of an earlier server process, read back from the store: its last state and result. One the
    server stopped in the middle (no final bundle adjustment) is failed; one that ended (its final bundle
    adjustment done, raised or given up on: see CalibrationRun.stop and ANSWER_TIMEOUT_S) can still be
    applied."""

    revision: Final = 0  # it does not change, except by apply (whose answer carries the new state)

    def __init__(self, record: RunRecord, persist: Callable[[RunRecord], None] | None = None) -> None:
        state = record.state
        if state.status == "running" or (not record.ended and state.status != "applied"):
            state = state.model_copy(update={"status": "failed",
                                             "error": state.error or "the server stopped before the run ended"})
        self._record = RunRecord(state, record.poses_world_camera, record.unconstrained, record.ended)
        self._persist = persist
        self.run_id = state.run_id

    @property
    def status(self) -> str:
        return self._record.state.status

    @property
    def error(self) -> str | None:
        return self._record.state.error

    @property
    def applied_version(self) -> int | None:
        return self._record.state.applied_version

    def on_frameset(self, frameset: Frameset, cameras: Mapping[str, CameraModel]) -> None:
        """Never listening (it ended in an earlier process)."""

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Nothing to stop."""

    def close(self) -> None:
        """Nothing to end."""

    def state(self) -> CalibrationRunState:
        return self._record.state

    def result_extrinsics(self) -> tuple[dict[str, Extrinsics], dict[str, str]]:
        r = self._record
        return result_of(r.state, r.poses_world_camera, r.unconstrained)

    def applied_record(self, version: int) -> RunRecord:
        """See CalibrationRun.applied_record."""
        r = self._record
        return applied_record(r.state, r.poses_world_camera, r.unconstrained, version)

    def mark_applied(self, version: int) -> None:
        self._record = self.applied_record(version)
        if self._persist is not None:
            try:
                self._persist(self._record)
            except Exception:
                log.exception(kv("calibration_run_persist_failed", run=self.run_id))


AnyRun = CalibrationRun | StoredRun


class RunRegistry:
    """The runs of the server: this process's, and (with a store) those of earlier ones, read back at
    start; run ids continue where the store's end. Each run's progress and result are written to the
    store as they come (applied results are calibration versions besides)."""

    def __init__(self, store: RunStore | None = None) -> None:
        self._store = store
        self._runs: dict[int, AnyRun] = {}
        if store is not None:
            for record in store.load():
                self._runs[record.state.run_id] = StoredRun(record, store.save)
        self._next_id = (store.last_run_id() if store is not None else 0) + 1
        self._lock = threading.Lock()

    def create(self, cameras: Mapping[str, CameraModel], T_initial: Mapping[str, NDArray[np.float64]],
               settings: CalibrationSettings, reference_camera: str | None) -> CalibrationRun:
        with self._lock:
            run = CalibrationRun(self._next_id, cameras, T_initial, settings, reference_camera,
                                 persist=self._store.save if self._store is not None else None)
            self._runs[run.run_id] = run
            self._next_id += 1
            return run

    def get(self, run_id: int) -> AnyRun | None:
        return self._runs.get(run_id)

    def all(self) -> list[AnyRun]:
        return list(self._runs.values())

    def running(self) -> AnyRun | None:
        return next((r for r in self._runs.values() if r.status == "running"), None)

    def close(self) -> None:
        """Server shutdown: end every run's child process."""
        for run in self.all():
            run.close()
