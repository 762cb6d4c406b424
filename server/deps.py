"""FastAPI dependencies, declared once as `Annotated` aliases."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Header, HTTPException, status
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from server.auth import bearer_token, same_secret
from server.hub import Hub
from server.settings import Settings
from server.store.db import session_scope
from server.store.sensors import get_sensor


def _settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.settings


def _hub(conn: HTTPConnection) -> Hub:
    return conn.app.state.hub


def _session(conn: HTTPConnection) -> Iterator[Session]:
    with session_scope(conn.app.state.session_factory) as session:
        yield session


SettingsDep = Annotated[Settings, Depends(_settings)]
HubDep = Annotated[Hub, Depends(_hub)]
# scope="function": the unit of work commits before the response leaves, so a client that acts on
# a 201 (e.g. PUT /cameras right after POST /sensors) never races the commit.
SessionDep = Annotated[Session, Depends(_session, scope="function")]
AuthorizationHeader = Annotated[str | None, Header(description="Bearer <token>")]

_UNAUTHENTICATED = {"WWW-Authenticate": "Bearer"}


def _require_admin(settings: SettingsDep, authorization: AuthorizationHeader = None) -> None:
    token = bearer_token(authorization)
    if token is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "admin token required", _UNAUTHENTICATED)
    if not same_secret(token, settings.admin_token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "not the admin token")


async def _require_sensor(sensor_id: str, session: SessionDep, hub: HubDep,
                          authorization: AuthorizationHeader = None) -> str:
    """The path's sensor id, once the bearer token proves the caller is that sensor."""
    token = bearer_token(authorization)
    if token is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "sensor token required", _UNAUTHENTICATED)
    row = get_sensor(session, sensor_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown sensor {sensor_id!r}")
    if not await run_in_threadpool(hub.token_cache.verify, sensor_id, token, row.token_hash):
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"token is not the token of sensor {sensor_id!r}")
    return sensor_id


AdminDep = Annotated[None, Depends(_require_admin)]
SensorAuthDep = Annotated[str, Depends(_require_sensor)]
