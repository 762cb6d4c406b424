"""Calibration versions: each a full set of extrinsics; exactly one (or none) is active."""

from __future__ import annotations

from collections.abc import Mapping

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from api.camera import Extrinsics
from api.rest import CalibrationVersionInfo
from server.store.models import CalibrationVersionRow


class UnknownCalibrationError(LookupError):
    pass


def create_calibration_version(
    session: Session,
    extrinsics: Mapping[str, Extrinsics],
    source: str,
    *,
    residual_px: float | None = None,
    note: str | None = None,
    activate: bool = True,
) -> CalibrationVersionRow:
    row = CalibrationVersionRow(
        source=source, residual_px=residual_px, note=note, active=False,
        extrinsics={sid: e.T_world_camera for sid, e in extrinsics.items()},
    )
    session.add(row)
    session.flush()
    if activate:
        activate_calibration(session, row.version)
    return row


def activate_calibration(session: Session, version: int) -> CalibrationVersionRow:
    """Make `version` the only active one (also how a rollback is done). Raises UnknownCalibrationError."""
    row = session.get(CalibrationVersionRow, version)
    if row is None:
        raise UnknownCalibrationError(version)
    session.execute(update(CalibrationVersionRow).where(CalibrationVersionRow.version != version)
                    .values(active=False))
    row.active = True
    session.flush()
    return row


def active_calibration(session: Session) -> CalibrationVersionRow | None:
    return session.scalars(select(CalibrationVersionRow).where(CalibrationVersionRow.active)).first()


def list_calibrations(session: Session) -> list[CalibrationVersionRow]:
    return list(session.scalars(select(CalibrationVersionRow).order_by(CalibrationVersionRow.version)))


def active_extrinsics(session: Session) -> tuple[int | None, dict[str, Extrinsics]]:
    """(active version, {sensor_id: T_world_camera}); (None, {}) before any calibration."""
    row = active_calibration(session)
    if row is None:
        return None, {}
    return row.version, {sid: Extrinsics(T_world_camera=T) for sid, T in row.extrinsics.items()}


def calibration_info(row: CalibrationVersionRow) -> CalibrationVersionInfo:
    return CalibrationVersionInfo(
        version=row.version, source=row.source, created_at=row.created_at.isoformat(), active=row.active,
        residual_px=row.residual_px, note=row.note,
        extrinsics={sid: Extrinsics(T_world_camera=T) for sid, T in row.extrinsics.items()},
    )
