"""Calibration runs kept in the store: progress and result written as they come, read back at start."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from server_factories import INTRINSICS

from api.camera import CameraModel
from api.rest import CalibrationRunState
from server.calibration.run import CalibrationRun, RunNotReadyError, RunRegistry, StoredRun
from server.store.db import make_engine, make_session_factory, session_scope
from server.store.migrate import upgrade_to_head
from server.store.models import CalibrationRunRow
from server.store.runs import RunRecord, RunStore


@pytest.fixture
def store(tmp_path: Path) -> RunStore:
    url = f"sqlite:///{tmp_path / 'store.db'}"
    upgrade_to_head(url)
    return RunStore(make_session_factory(make_engine(url)))


def _pose(x_m: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x_m
    return T


def _record(run_id: int, status: str, ended: bool, cycles: int = 5) -> RunRecord:
    state = CalibrationRunState(run_id=run_id, status=status, reference_camera="a", elapsed_s=12.0,  # type: ignore[arg-type]
                                framesets_seen=100, framesets_used=90, hypotheses_total=80, hypotheses_queued=50,
                                hypotheses_used=400, cycles=cycles, converged=False, cameras=[],
                                unconstrained={"c": "no person seen"})
    return RunRecord(state, {"a": _pose(0.0), "b": _pose(1.0), "c": _pose(2.0)}, {"c": "no person seen"}, ended)


def test_records_round_trip_and_replace(store: RunStore) -> None:
    assert store.load() == [] and store.last_run_id() == 0
    store.save(_record(2, "running", ended=False))
    store.save(_record(1, "finished", ended=True))
    store.save(_record(2, "finished", ended=True, cycles=9))  # the same run, later
    back = store.load()
    assert [(r.state.run_id, r.state.status, r.ended, r.state.cycles) for r in back] == [
        (1, "finished", True, 5), (2, "finished", True, 9)]
    np.testing.assert_array_equal(back[0].poses_world_camera["b"], _pose(1.0))
    assert back[0].unconstrained == {"c": "no person seen"} and store.last_run_id() == 2


def test_a_run_stopped_in_the_middle_reads_back_failed() -> None:
    run = StoredRun(_record(3, "running", ended=False))
    assert run.status == "failed" and run.error == "the server stopped before the run ended"
    shut = StoredRun(RunRecord(_record(4, "stopped", ended=False).state.model_copy(
        update={"error": "the server shut down before the run ended"}), {}, {}, ended=False))
    assert shut.status == "failed" and "shut down" in (shut.error or "")
    assert StoredRun(_record(5, "running", ended=True)).status == "failed"  # still running: never ended


def test_a_row_that_no_longer_reads_is_skipped_not_fatal(store: RunStore, caplog: pytest.LogCaptureFixture) -> None:
    store.save(_record(1, "finished", ended=True))
    with session_scope(store._factory) as s:
        s.add(CalibrationRunRow(run_id=2, status="finished", ended=True, state={"run_id": 2, "mystery": 1},
                                poses={}, unconstrained={}))
    with caplog.at_level(logging.WARNING):
        assert [r.run_id for r in RunRegistry(store).all()] == [1]
    assert "calibration_run_unreadable run=2" in caplog.text
    assert store.last_run_id() == 2  # its id is not given out again


def test_a_finished_run_read_back_can_be_applied_once() -> None:
    saved: list[RunRecord] = []
    run = StoredRun(_record(5, "finished", ended=True), saved.append)
    ours, bad = run.result_extrinsics()
    assert sorted(ours) == ["a", "b"] and bad == {"c": "no person seen"}
    run.stop()  # nothing to stop
    run.mark_applied(7)
    assert run.status == "applied" and run.applied_version == 7 and run.state().applied_version == 7
    assert [(r.state.status, r.ended) for r in saved] == [("applied", True)]
    with pytest.raises(RunNotReadyError):
        StoredRun(_record(6, "finished", ended=True, cycles=0)).result_extrinsics()


def test_the_registry_reads_runs_back_and_continues_their_ids(store: RunStore) -> None:
    store.save(_record(1, "applied", ended=True))
    store.save(_record(2, "running", ended=False))
    registry = RunRegistry(store)
    assert [(r.run_id, r.status) for r in registry.all()] == [(1, "applied"), (2, "failed")]
    assert registry.running() is None
    cams = {sid: CameraModel(INTRINSICS, _pose(x)) for sid, x in (("a", 0.0), ("b", 1.0))}
    run = registry.create(cams, {sid: c.T_world_camera for sid, c in cams.items()}, None, None)  # type: ignore[arg-type]
    assert run.run_id == 3
    run.stop()  # never started: ends in this process, with the end solve
    back = {r.state.run_id: r for r in store.load()}
    assert back[3].state.status == "stopped" and back[3].ended
    assert [r.run_id for r in RunRegistry(store).all()] == [1, 2, 3]


def test_progress_is_written_at_most_every_few_seconds_and_the_end_always() -> None:
    saved: list[RunRecord] = []
    cams = {sid: CameraModel(INTRINSICS, _pose(x)) for sid, x in (("a", 0.0), ("b", 1.0))}
    run = CalibrationRun(1, cams, {sid: c.T_world_camera for sid, c in cams.items()}, persist=saved.append)
    for _ in range(3):
        run._save()  # three progress writes within PERSIST_EVERY_S: one
    assert [(r.state.status, r.ended) for r in saved] == [("running", False)]
    run.stop()
    assert [(r.state.status, r.ended) for r in saved] == [("running", False), ("stopped", True)]
    run.mark_applied(4)
    assert saved[-1].state.status == "applied" and saved[-1].state.applied_version == 4
