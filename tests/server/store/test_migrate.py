"""Alembic builds the schema from an empty database and is idempotent; SQLite gets WAL + FKs."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from server.store.db import make_engine
from server.store.migrate import upgrade_to_head
from server.store.models import Base


def test_upgrade_from_empty_creates_every_table_and_is_repeatable(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    upgrade_to_head(url)
    upgrade_to_head(url)  # second start: nothing to do, no error
    engine = make_engine(url)
    tables = set(inspect(engine).get_table_names())
    assert set(Base.metadata.tables) <= tables
    assert "alembic_version" in tables
    for name, table in Base.metadata.tables.items():
        db_columns = {c["name"] for c in inspect(engine).get_columns(name)}
        assert db_columns == set(table.columns.keys()), name
    with engine.connect() as conn:
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0002"
    engine.dispose()


def test_sqlite_connections_use_wal_and_enforce_foreign_keys(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'fk.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    with engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        with pytest.raises(IntegrityError):
            conn.execute(text("INSERT INTO cameras (sensor_id, updated_at) VALUES ('ghost', '2024-01-01')"))
    engine.dispose()
