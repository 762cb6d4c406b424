from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from server.deps import HubDep, SessionDep
from server.metrics import exposition, snapshot

router = APIRouter(tags=["metrics"])

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(hub: HubDep, session: SessionDep) -> PlainTextResponse:
    """Prometheus text format: percepts/s and drops per sensor, fusion time and feedback latency
    histograms, active tracks, WebSocket connections (sensors and 3D-view browsers)."""
    return PlainTextResponse(exposition(snapshot(hub, hub.sensor_infos(session))), media_type=CONTENT_TYPE)
