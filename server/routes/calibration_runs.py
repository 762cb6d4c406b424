"""Calibration runs: start one on the live streams, watch it, stop it, apply its result.

Runs live in a registry on app.state, which keeps each run's progress and result in the store (a
restart keeps them; a run the server stopped in the middle is failed); an applied result is an
ordinary calibration version (GET /calibrations, POST /calibrations/{v}/activate rolls back).
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, WebSocket, WebSocketDisconnect, status
from starlette.requests import HTTPConnection

from api.rest import CalibrationRunCreate, CalibrationRunState, CalibrationVersionInfo
from server.calibration.config import CalibrationSettings
from server.calibration.run import TERMINAL, AnyRun, RunNotReadyError, RunRegistry, run_cameras
from server.deps import AdminDep, HubDep, SessionDep
from server.store.calibrations import active_extrinsics, calibration_info, create_calibration_version
from server.store.cameras import camera_infos
from server.store.runs import save_run

router = APIRouter(prefix="/calibration/runs", tags=["calibration"])
PROGRESS_POLL_S = 0.25
NOTE_ERROR_CHARS = 200  # of a run's error in its applied version's note (a GTSAM message runs to lines)


def _registry(conn: HTTPConnection) -> RunRegistry:
    registry: RunRegistry = conn.app.state.calibration_runs  # made at start (server.app), with earlier runs
    return registry


RegistryDep = Annotated[RunRegistry, Depends(_registry)]


def _run(registry: RunRegistry, run_id: int) -> AnyRun:
    run = registry.get(run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown calibration run {run_id}")
    return run


@router.post("", status_code=status.HTTP_201_CREATED,
             responses={409: {"description": "a run is already running"},
                        422: {"description": "too few cameras, unknown reference camera"}})
async def start_run(body: CalibrationRunCreate, hub: HubDep, session: SessionDep, registry: RegistryDep,
                    _: AdminDep) -> CalibrationRunState:
    if body.height_min_m >= body.height_max_m:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "height_min_m must be below height_max_m")
    if (running := registry.running()) is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"calibration run {running.run_id} is still running")
    settings = CalibrationSettings(height_min_m=body.height_min_m, height_max_m=body.height_max_m,
                                   duration_s=body.duration_s, auto_stop=body.auto_stop, seed=body.seed)
    try:
        cameras, initial = run_cameras(camera_infos(session), body.initial_extrinsics)
        run = registry.create(cameras, initial, settings, body.reference_camera)
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    hub.add_frameset_listener(run.on_frameset)  # on the event loop, like the hub's own calls
    run.start()
    return run.state()


@router.get("")
def list_runs(registry: RegistryDep) -> list[CalibrationRunState]:
    return [r.state() for r in registry.all()]


@router.get("/{run_id}", responses={404: {"description": "unknown run"}})
def get_run(run_id: int, registry: RegistryDep) -> CalibrationRunState:
    return _run(registry, run_id).state()


@router.post("/{run_id}/stop", responses={404: {"description": "unknown run"}})
async def stop_run(run_id: int, hub: HubDep, registry: RegistryDep, _: AdminDep) -> CalibrationRunState:
    run = _run(registry, run_id)
    hub.remove_frameset_listener(run.on_frameset)
    await asyncio.to_thread(run.stop)  # the child's final bundle adjustment: this request waits, not the loop
    return run.state()


@router.post("/{run_id}/apply", responses={404: {"description": "unknown run"},
                                           409: {"description": "no result yet, already applied, or failed"}})
async def apply_run(run_id: int, hub: HubDep, session: SessionDep, registry: RegistryDep,
                    _: AdminDep) -> CalibrationVersionInfo:
    """Store the run's poses as a new active calibration version (the run stops). Unconstrained
    cameras keep their current pose; the note names them."""
    run = _run(registry, run_id)
    if run.status == "applied":
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run_id} was applied as version {run.applied_version}")
    try:
        ours, unconstrained = run.result_extrinsics()
    except RunNotReadyError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    if not ours:
        raise HTTPException(status.HTTP_409_CONFLICT, f"no camera is constrained: {unconstrained}")
    hub.remove_frameset_listener(run.on_frameset)
    await asyncio.to_thread(run.stop)  # the child's final bundle adjustment: this request waits, not the loop
    # Checked again after the wait (no await from here to mark_applied): a second apply of the same
    # run that waited alongside finds it applied; a run whose process failed is not stored.
    if run.status == "applied":
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run_id} was applied as version {run.applied_version}")
    if run.status == "failed":
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run_id} failed: {run.error}")
    ours, unconstrained = run.result_extrinsics()  # the poses after it
    if not ours:
        raise HTTPException(status.HTTP_409_CONFLICT, f"no camera is constrained: {unconstrained}")
    state = run.state()
    _, current = active_extrinsics(session)
    note = version_note(state, unconstrained)
    row = create_calibration_version(session, {**current, **ours}, source="calibration_run",
                                     residual_px=state.reprojection_px, note=note)
    save_run(session, run.applied_record(row.version))  # one transaction: the version and the run applied
    session.commit()
    run.mark_applied(row.version)
    hub.calibration_changed()
    return calibration_info(row)


def version_note(state: CalibrationRunState, unconstrained: Mapping[str, str]) -> str:
    """The note of the calibration version a run is applied as: its size, the cameras it left as they were,
    and its error if it has one (e.g. the final bundle adjustment failed or timed out: the online
    estimate), the error's first line cut to NOTE_ERROR_CHARS."""
    note = f"run {state.run_id}: {state.cycles} cycles, {state.hypotheses_used} hypotheses"
    if unconstrained:
        note += "; unchanged (unconstrained): " + ", ".join(sorted(unconstrained))
    if state.error:
        first_line = state.error.splitlines()[0]
        note += "; " + (first_line if len(first_line) <= NOTE_ERROR_CHARS else first_line[:NOTE_ERROR_CHARS] + "…")
    return note


@router.websocket("/{run_id}/progress")
async def progress(websocket: WebSocket, run_id: int) -> None:
    """A CalibrationRunState JSON message whenever the run changes; closed after its final state."""
    registry = _registry(websocket)
    run = registry.get(run_id)
    await websocket.accept()
    if run is None:
        await websocket.close(code=4404, reason=f"unknown calibration run {run_id}")
        return
    seen = -1
    try:
        while True:
            if run.revision != seen:
                seen = run.revision
                state = run.state()  # a copy of the child's latest snapshot: never waits for a solve
                await websocket.send_text(state.model_dump_json())
                if state.status in TERMINAL:
                    break
            await asyncio.sleep(PROGRESS_POLL_S)
        await websocket.close()
    except WebSocketDisconnect:
        return
