"""The one Settings object of the backend, read once at start from `SMARTEDGE_*` environment variables."""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ADMIN_TOKEN_FILE = "admin_token"


class Settings(BaseSettings):
    """Backend configuration. Constructing it creates `data_dir` and, when no admin token is given,
    generates one into `data_dir/admin_token` (mode 0600) or reuses the one stored there."""

    model_config = SettingsConfigDict(env_prefix="SMARTEDGE_", extra="ignore")

    data_dir: Path = Path("./data")
    database_url: str = Field(default="", description="SQLAlchemy URL; default sqlite file in data_dir")
    admin_token: str | None = Field(default=None, min_length=16)
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    max_message_bytes: int = Field(default=256 * 1024, gt=0)
    sensor_queue_len: int = Field(default=64, gt=0, description="outgoing messages buffered per sensor")
    pipeline_queue_len: int = Field(default=8, gt=0, description="framesets waiting for the pipeline")
    # Reference parameters: views older than 67 ms relative to the newest of a frameset are dropped.
    frameset_window_s: float = Field(default=0.067, gt=0)
    frameset_max_wait_s: float = Field(default=0.03, gt=0, description="wait for slower sensors, s")
    sensor_active_timeout_s: float = Field(default=1.0, gt=0, description="silent longer = not expected")
    default_pipeline_delay_s: float = Field(default=0.10, ge=0)
    feedback_enabled: bool = True
    auto_register: bool = Field(default=False, description="accept unknown sensors on first hello")
    dashboard_host: str = "127.0.0.1"
    dashboard_port: int = Field(default=0, ge=0, le=65535, description="viser 3D view port; 0 = off")
    dashboard_rate_hz: float = Field(default=15.0, gt=0, description="3D view refresh cap")
    scene_log_path: Path | None = Field(
        default=None, description="append every fused scene as a JSON line (benchmarks, recordings)")

    map_autosave_s: float = Field(default=300.0, ge=0, description="map snapshot interval, s; 0 = only at shutdown")
    map_queue_len: int = Field(default=16, gt=0, description="semantic clouds waiting for the mapper")

    @model_validator(mode="after")
    def _resolve(self) -> Settings:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'smartedge.db').resolve()}"
        if self.admin_token is None:
            self.admin_token = _stored_admin_token(self.data_dir / ADMIN_TOKEN_FILE)
        return self


def _stored_admin_token(path: Path) -> str:
    if path.exists():
        return path.read_text().strip()
    token = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token
