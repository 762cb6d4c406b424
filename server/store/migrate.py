"""Schema upgrades at server start: Alembic owns the schema (never `create_all`)."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config

import migrations


def script_location() -> Path:
    """The directory of the `migrations` package (an editable install may see it as a namespace
    package, so look through its path for the one holding env.py)."""
    for entry in migrations.__path__:
        if (Path(entry) / "env.py").is_file():
            return Path(entry)
    raise FileNotFoundError("migrations/env.py not found on the migrations package path")


def alembic_config(database_url: str) -> Config:
    """A programmatic Alembic config whose scripts are the installed `migrations` package."""
    config = Config()
    config.set_main_option("script_location", str(script_location()))
    config.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    return config


def upgrade_to_head(database_url: str) -> None:
    command.upgrade(alembic_config(database_url), "head")
