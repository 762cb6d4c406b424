"""Registered sensors and their hashed tokens."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from api.messages import SensorKind
from server.auth import hash_token
from server.store.models import SensorRow


class SensorExistsError(ValueError):
    pass


def register_sensor(session: Session, sensor_id: str, kind: SensorKind, token: str) -> SensorRow:
    """Add a sensor whose plain `token` is stored only as a salted hash. Raises SensorExistsError."""
    if session.get(SensorRow, sensor_id) is not None:
        raise SensorExistsError(sensor_id)
    row = SensorRow(id=sensor_id, kind=SensorKind(kind).value, token_hash=hash_token(token))
    session.add(row)
    session.flush()
    return row


def get_sensor(session: Session, sensor_id: str) -> SensorRow | None:
    return session.get(SensorRow, sensor_id)


def list_sensors(session: Session) -> list[SensorRow]:
    return list(session.scalars(select(SensorRow).order_by(SensorRow.id)))


def set_sensor_kind(session: Session, sensor_id: str, kind: SensorKind) -> None:
    row = session.get(SensorRow, sensor_id)
    if row is not None and row.kind != kind.value:
        row.kind = kind.value
