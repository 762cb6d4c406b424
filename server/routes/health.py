from __future__ import annotations

import time

from fastapi import APIRouter
from sqlalchemy import text

from api.rest import Health
from api.version import PROTOCOL_VERSION, SOFTWARE_VERSION
from server.deps import HubDep, SessionDep

router = APIRouter(tags=["health"])


@router.get("/health")
async def health(hub: HubDep, session: SessionDep) -> Health:
    session.execute(text("SELECT 1"))
    return Health(status="ok", version=SOFTWARE_VERSION, protocol_version=PROTOCOL_VERSION,
                  uptime_s=time.time() - hub.started_at_s, database=session.get_bind().dialect.name,
                  sensors_connected=hub.connected_count)
