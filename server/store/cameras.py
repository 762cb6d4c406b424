"""Cameras: intrinsics and the rough extrinsics guess a sensor announces, plus the active pose."""

from __future__ import annotations

import logging

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from api.camera import Extrinsics, Intrinsics
from api.rest import CameraInfo, CameraUpdate
from server.logs import kv
from server.store.calibrations import active_extrinsics, create_calibration_version
from server.store.models import CameraRow, SensorRow, utc_now

log = logging.getLogger(__name__)


def upsert_camera(
    session: Session,
    sensor_id: str,
    intrinsics: Intrinsics | None = None,
    extrinsics_guess: Extrinsics | None = None,
) -> CameraRow:
    """Create the camera row of a sensor or update the given fields (None leaves a field as is)."""
    row = session.get(CameraRow, sensor_id)
    if row is None:
        row = CameraRow(sensor_id=sensor_id)
        session.add(row)
    if intrinsics is not None:
        row.intrinsics = intrinsics.model_dump(mode="json")
    if extrinsics_guess is not None:
        row.extrinsics_guess = extrinsics_guess.model_dump(mode="json")
    row.updated_at = utc_now()
    session.flush()
    return row


def get_camera_row(session: Session, sensor_id: str) -> CameraRow | None:
    return session.get(CameraRow, sensor_id)


def camera_infos(session: Session) -> list[CameraInfo]:
    """Every camera with its active extrinsics: the active calibration's, else the guess."""
    version, calibrated = active_extrinsics(session)
    rows = session.scalars(select(CameraRow).order_by(CameraRow.sensor_id))
    return [_info(row, version, calibrated) for row in rows]


def camera_info(session: Session, sensor_id: str) -> CameraInfo | None:
    row = session.get(CameraRow, sensor_id)
    if row is None:
        return None
    version, calibrated = active_extrinsics(session)
    return _info(row, version, calibrated)


def _stored_intrinsics(row: CameraRow) -> Intrinsics | None:
    """The row's intrinsics. One stored before distortion past OpenCV's fifth coefficient was refused
    keeps being read as it was used then: with the first five."""
    if not row.intrinsics:
        return None
    try:
        return Intrinsics.model_validate(row.intrinsics)
    except ValidationError:
        legacy = {**row.intrinsics, "distortion": list(row.intrinsics.get("distortion") or [])[:5]}
        intrinsics = Intrinsics.model_validate(legacy)  # anything else wrong is a broken store: raise
        log.warning(kv("camera_distortion_truncated", sensor=row.sensor_id,
                       reason="stored coefficients past the fifth are not supported and stay unused"))
        return intrinsics


def _info(row: CameraRow, version: int | None, calibrated: dict[str, Extrinsics]) -> CameraInfo:
    intrinsics = _stored_intrinsics(row)
    if row.sensor_id in calibrated:
        return CameraInfo(sensor_id=row.sensor_id, intrinsics=intrinsics,
                          extrinsics=calibrated[row.sensor_id], calibration_version=version)
    guess = Extrinsics.model_validate(row.extrinsics_guess) if row.extrinsics_guess else None
    return CameraInfo(sensor_id=row.sensor_id, intrinsics=intrinsics, extrinsics=guess)


class UnknownSensorError(LookupError):
    pass


def update_camera(session: Session, sensor_id: str, update: CameraUpdate) -> bool:
    """Apply a PUT: intrinsics replace the stored ones; new extrinsics become a new, active
    calibration version (the active set with this camera's pose replaced). True when the
    calibration changed. Raises UnknownSensorError."""
    if session.get(SensorRow, sensor_id) is None:
        raise UnknownSensorError(sensor_id)
    upsert_camera(session, sensor_id, intrinsics=update.intrinsics)
    if update.extrinsics is None:
        return False
    _, current = active_extrinsics(session)
    create_calibration_version(session, {**current, sensor_id: update.extrinsics}, source="manual",
                               note=f"PUT /cameras/{sensor_id}")
    return True
