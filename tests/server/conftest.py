from __future__ import annotations

from pathlib import Path

import pytest

from server.settings import Settings


@pytest.fixture
def server_settings(tmp_path: Path) -> Settings:
    """Settings on a fresh data directory, with a fixed admin token."""
    return Settings(data_dir=tmp_path / "data", admin_token="admin-token-for-tests-0123456789")
