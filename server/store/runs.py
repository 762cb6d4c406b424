"""Calibration runs: each run's latest state and result (written as it progresses), read back at start."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from api.rest import CalibrationRunState
from server.logs import kv
from server.store.db import session_scope
from server.store.models import CalibrationRunRow, utc_now

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunRecord:
    """What is kept of a run: its REST state, every camera's pose, the unconstrained ones, and whether it
    came to its proper end."""

    state: CalibrationRunState
    poses_world_camera: dict[str, NDArray[np.float64]]
    unconstrained: dict[str, str]
    ended: bool


def save_run(session: Session, record: RunRecord) -> None:
    """Insert or replace the run's row."""
    row = session.get(CalibrationRunRow, record.state.run_id)
    if row is None:
        row = CalibrationRunRow(run_id=record.state.run_id)
        session.add(row)
    row.status = record.state.status
    row.ended = record.ended
    row.state = record.state.model_dump(mode="json")
    row.poses = {sid: np.asarray(T, dtype=np.float64).tolist() for sid, T in record.poses_world_camera.items()}
    row.unconstrained = dict(record.unconstrained)
    row.updated_at = utc_now()
    session.flush()


def load_runs(session: Session) -> list[RunRecord]:
    """Every stored run that still reads as one, oldest first (a row that does not is logged and skipped:
    it must not keep the server from starting)."""
    out = []
    for row in session.scalars(select(CalibrationRunRow).order_by(CalibrationRunRow.run_id)):
        try:
            out.append(_record(row))
        except (ValidationError, TypeError, ValueError) as e:
            log.warning(kv("calibration_run_unreadable", run=row.run_id, error=str(e).splitlines()[0]))
    return out


def last_run_id(session: Session) -> int:
    """The highest stored run id (0 when none)."""
    return int(session.scalar(select(func.max(CalibrationRunRow.run_id))) or 0)


def _record(row: CalibrationRunRow) -> RunRecord:
    poses: dict[str, Any] = row.poses or {}
    return RunRecord(state=CalibrationRunState.model_validate(row.state),
                     poses_world_camera={sid: np.asarray(T, dtype=np.float64) for sid, T in poses.items()},
                     unconstrained=dict(row.unconstrained or {}), ended=bool(row.ended))


class RunStore:
    """The runs table through its own short sessions (the run's threads and the request threads write)."""

    def __init__(self, factory: sessionmaker[Session]) -> None:
        self._factory = factory

    def save(self, record: RunRecord) -> None:
        with session_scope(self._factory) as session:
            save_run(session, record)

    def load(self) -> list[RunRecord]:
        with session_scope(self._factory) as session:
            return load_runs(session)

    def last_run_id(self) -> int:
        with session_scope(self._factory) as session:
            return last_run_id(session)
