from __future__ import annotations

import stat
from pathlib import Path

import pytest

from server.settings import Settings


def test_admin_token_is_generated_once_with_private_mode(tmp_path: Path) -> None:
    first = Settings(data_dir=tmp_path)
    path = tmp_path / "admin_token"
    assert first.admin_token and len(first.admin_token) >= 40
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert Settings(data_dir=tmp_path).admin_token == first.admin_token


def test_env_prefix_and_database_default(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SMARTEDGE_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("SMARTEDGE_PORT", "9123")
    monkeypatch.setenv("SMARTEDGE_ADMIN_TOKEN", "from-the-environment-123")
    s = Settings()
    assert s.port == 9123 and s.admin_token == "from-the-environment-123"
    assert s.database_url == f"sqlite:///{(tmp_path / 'd' / 'smartedge.db').resolve()}"
    assert not (tmp_path / "d" / "admin_token").exists()
    assert s.auto_register is False and s.max_message_bytes == 256 * 1024
