"""Alembic migrations of the smartedge store; `server.store.migrate.upgrade_to_head` runs them."""
