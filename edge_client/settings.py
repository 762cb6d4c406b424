"""The sensor daemon's one Settings object: read once at start from the environment and the CLI.

Every field can come from an environment variable `SMARTEDGE_SENSOR_<FIELD>` (e.g.
`SMARTEDGE_SENSOR_TOKEN`, which keeps the token out of `ps`); CLI flags override them.
"""

from __future__ import annotations

from typing import Annotated
from urllib.parse import urlsplit, urlunsplit

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from api.messages import SENSOR_ID_PATTERN, Encoding, SensorKind

STREAM_PATH = "/api/v1/sensors/{sensor_id}/stream"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SMARTEDGE_SENSOR_", extra="forbid")

    server_url: str = Field(default="http://127.0.0.1:8000",
                            description="backend base URL: http(s):// or ws(s)://host:port")
    sensor_id: Annotated[str, Field(pattern=SENSOR_ID_PATTERN)]
    token: str = Field(default="", repr=False, description="the sensor's bearer token")
    kind: SensorKind = SensorKind.static
    encoding: Encoding = Encoding.msgpack

    # Link: buffering while the backend is away, and reconnecting.
    buffer_max_percepts: Annotated[int, Field(ge=1, le=100_000)] = 300  # 10 s at 30 Hz
    buffer_max_age_s: Annotated[float, Field(gt=0)] = 5.0  # older buffered percepts are useless to fusion
    backoff_initial_s: Annotated[float, Field(gt=0)] = 0.2
    backoff_max_s: Annotated[float, Field(gt=0)] = 5.0
    open_timeout_s: Annotated[float, Field(gt=0)] = 5.0
    hello_timeout_s: Annotated[float, Field(gt=0)] = 5.0
    drain_timeout_s: Annotated[float, Field(ge=0)] = 2.0  # at shutdown: time to flush the buffer

    # Pacing: after a stall, frames at most this late (s) are still perceived, oldest first, when
    # perception has room (its median time per frame under half a frame period), so a stall of the
    # whole machine does not take the same frame from every sensor; later ones, or any late frame
    # when perception has no room, give way to the newest frame due (0: the newest always wins).
    catch_up_s: Annotated[float, Field(ge=0)] = 0.2

    # Feedback and status.
    feedback_max_age_s: Annotated[float, Field(gt=0)] = 0.5
    feedback_delay_initial_s: Annotated[float, Field(ge=0)] = 0.10
    feedback_delay_smoothing: Annotated[float, Field(gt=0, le=1)] = 0.1  # moving-average weight of a sample
    status_period_s: Annotated[float, Field(gt=0)] = 1.0

    @field_validator("server_url")
    @classmethod
    def _url(cls, v: str) -> str:
        parts = urlsplit(v)
        if parts.scheme not in ("http", "https", "ws", "wss") or not parts.netloc:
            raise ValueError(f"server_url must be http(s):// or ws(s)://host[:port], got {v!r}")
        return v

    def stream_url(self) -> str:
        """The sensor's WebSocket URL: ws(s)://host/api/v1/sensors/{id}/stream."""
        parts = urlsplit(self.server_url)
        scheme = {"http": "ws", "https": "wss"}.get(parts.scheme, parts.scheme)
        path = parts.path.rstrip("/") + STREAM_PATH.format(sensor_id=self.sensor_id)
        return urlunsplit((scheme, parts.netloc, path, "", ""))
