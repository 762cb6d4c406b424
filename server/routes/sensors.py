from __future__ import annotations

import time

from fastapi import APIRouter, HTTPException, Request, status

from api.messages import Error, ErrorCode
from api.rest import PerceptsAccepted, SensorCreate, SensorCreated, SensorInfo
from server.auth import new_token
from server.deps import AdminDep, HubDep, SensorAuthDep, SessionDep
from server.ingest.rest import decode_percepts
from server.store.sensors import SensorExistsError, register_sensor

router = APIRouter(prefix="/sensors", tags=["sensors"])

_HTTP_STATUS = {
    ErrorCode.too_large: status.HTTP_413_CONTENT_TOO_LARGE,
    ErrorCode.malformed: status.HTTP_400_BAD_REQUEST,
    ErrorCode.unsupported_version: status.HTTP_400_BAD_REQUEST,
}


@router.get("")
async def list_sensors(hub: HubDep, session: SessionDep) -> list[SensorInfo]:
    """Open to read, like /scene, /cameras and /map: every read of the API is open and every write
    needs the admin token; a token on this one list would hide nothing the others show."""
    return hub.sensor_infos(session)


@router.post("", status_code=status.HTTP_201_CREATED, responses={409: {"description": "sensor exists"}})
def create_sensor(body: SensorCreate, session: SessionDep, _: AdminDep) -> SensorCreated:
    token = body.token or new_token()
    try:
        register_sensor(session, body.sensor_id, body.kind, token)
    except SensorExistsError:
        raise HTTPException(status.HTTP_409_CONFLICT, f"sensor {body.sensor_id!r} already exists") from None
    return SensorCreated(sensor_id=body.sensor_id, token=token)


@router.post("/{sensor_id}/percepts", openapi_extra={"requestBody": {"content": {
    "application/json": {"schema": {"type": "object", "description": "api.messages.Percepts"}},
    "application/msgpack": {"schema": {"type": "string", "format": "binary"}}}}})
async def post_percepts(sensor_id: SensorAuthDep, request: Request, hub: HubDep) -> PerceptsAccepted:
    """Percepts of one frame as JSON, or msgpack with `Content-Type: application/msgpack`."""
    body = await request.body()
    result = decode_percepts(body, request.headers.get("content-type", ""), hub.settings.max_message_bytes)
    if isinstance(result, Error):
        hub.on_error(sensor_id, f"{result.code.value}: {result.detail}")
        raise HTTPException(_HTTP_STATUS.get(result.code, status.HTTP_422_UNPROCESSABLE_CONTENT),
                            result.detail)
    frameset_id = hub.on_percepts(sensor_id, result, len(body), time.time())
    return PerceptsAccepted(accepted=frameset_id is not None, frameset_id=frameset_id)

