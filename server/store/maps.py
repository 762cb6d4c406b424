"""Map snapshots: an opaque blob (the mapping code's serialisation) with JSON metadata."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.store.models import MapSnapshotRow


def save_map_snapshot(session: Session, name: str, blob: bytes, meta: dict[str, Any] | None = None) -> int:
    row = MapSnapshotRow(name=name, blob=blob, meta=dict(meta or {}))
    session.add(row)
    session.flush()
    return row.id


def get_map_snapshot(session: Session, snapshot_id: int) -> MapSnapshotRow | None:
    return session.get(MapSnapshotRow, snapshot_id)


def list_map_snapshots(session: Session) -> list[MapSnapshotRow]:
    """Newest first; the blob is loaded lazily only when accessed."""
    return list(session.scalars(select(MapSnapshotRow).order_by(MapSnapshotRow.id.desc())))
