from __future__ import annotations

from fastapi import APIRouter, WebSocket

from server.auth import bearer_token
from server.deps import HubDep
from server.ingest.session import SensorSession

router = APIRouter(tags=["sensors"])


@router.websocket("/sensors/{sensor_id}/stream")
async def stream(ws: WebSocket, sensor_id: str, hub: HubDep) -> None:
    """Hello (JSON text frame) → HelloAck, then percepts up and feedback down. Token as
    `Authorization: Bearer <t>` or `?token=<t>` (browsers cannot set socket headers)."""
    token = bearer_token(ws.headers.get("authorization"), ws.query_params.get("token"))
    await SensorSession(ws, sensor_id, hub, token).run()
