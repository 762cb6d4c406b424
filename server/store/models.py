"""ORM tables. The schema itself is owned by Alembic (migrations/); keep both in step."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Dialect, Float, ForeignKey, Integer, LargeBinary, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator


def utc_now() -> datetime:
    return datetime.now(UTC)


class UtcDateTime(TypeDecorator[datetime]):
    """A UTC time that reads back with its zone: SQLite keeps no zone, so DateTime(timezone=True) alone
    returns naive times there, and a listing's `created_at` lost the "+00:00" the same row had when made."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return (value if value.tzinfo is not None else value.replace(tzinfo=UTC)).astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return None if value is None or value.tzinfo is not None else value.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    pass


class SensorRow(Base):
    __tablename__ = "sensors"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    token_hash: Mapped[str] = mapped_column(String(256))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)


class CameraRow(Base):
    __tablename__ = "cameras"

    sensor_id: Mapped[str] = mapped_column(String(64), ForeignKey("sensors.id", ondelete="CASCADE"),
                                           primary_key=True)
    intrinsics: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    extrinsics_guess: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    updated_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)


class CalibrationVersionRow(Base):
    __tablename__ = "calibration_versions"

    version: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    source: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    residual_px: Mapped[float | None] = mapped_column(Float, nullable=True)
    note: Mapped[str | None] = mapped_column(Text, nullable=True)
    active: Mapped[bool] = mapped_column(Boolean, default=False)
    # {sensor_id: 4×4 T_world_camera, row-major}
    extrinsics: Mapped[dict[str, Any]] = mapped_column(JSON)


class MapSnapshotRow(Base):
    __tablename__ = "map_snapshots"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    name: Mapped[str] = mapped_column(String(128))
    meta: Mapped[dict[str, Any]] = mapped_column(JSON)
    blob: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)  # listings skip the payload


class CalibrationRunRow(Base):
    __tablename__ = "calibration_runs"

    run_id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    status: Mapped[str] = mapped_column(String(16))
    # True once the run came to its proper end (final bundle adjustment done, or applied); a row still
    # False at the next start is a run the server stopped in the middle
    ended: Mapped[bool] = mapped_column(Boolean, default=False)
    state: Mapped[dict[str, Any]] = mapped_column(JSON)  # api.rest.CalibrationRunState
    poses: Mapped[dict[str, Any]] = mapped_column(JSON)  # {sensor_id: 4×4 T_world_camera}, all cameras
    unconstrained: Mapped[dict[str, Any]] = mapped_column(JSON)  # {sensor_id: reason}
    updated_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
