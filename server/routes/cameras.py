from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from api.messages import SensorId
from api.rest import CameraInfo, CameraUpdate
from server.deps import AdminDep, HubDep, SessionDep
from server.store.cameras import UnknownSensorError, camera_info, camera_infos, update_camera

router = APIRouter(prefix="/cameras", tags=["cameras"])


@router.get("")
def list_cameras(session: SessionDep) -> list[CameraInfo]:
    return camera_infos(session)


@router.get("/{sensor_id}", responses={404: {"description": "unknown camera"}})
def get_camera(sensor_id: SensorId, session: SessionDep) -> CameraInfo:
    return _found(camera_info(session, sensor_id), sensor_id)


@router.put("/{sensor_id}", responses={404: {"description": "unknown sensor"}})
async def put_camera(sensor_id: SensorId, body: CameraUpdate, session: SessionDep, hub: HubDep,
                     _: AdminDep) -> CameraInfo:
    try:
        calibration_changed = update_camera(session, sensor_id, body)
    except UnknownSensorError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown sensor {sensor_id!r}") from None
    session.commit()  # the hub reads the new state through its own session
    if calibration_changed:
        hub.calibration_changed()
    else:
        hub.reload_cameras()
    return _found(camera_info(session, sensor_id), sensor_id)


def _found(info: CameraInfo | None, sensor_id: str) -> CameraInfo:
    if info is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown camera {sensor_id!r}")
    return info
