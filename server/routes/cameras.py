from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response, status

from api.camera_file import CameraFileError
from api.messages import SensorId
from api.rest import CameraInfo, CameraUpdate
from server.calibration.camera_files import (
    MEDIA_TYPE,
    FileFormat,
    UnknownCamerasError,
    export_camera_file,
    import_cameras,
    parse_camera_files,
)
from server.deps import AdminDep, HubDep, SessionDep
from server.store.cameras import UnknownSensorError, camera_info, camera_infos, update_camera

router = APIRouter(prefix="/cameras", tags=["cameras"])


@router.get("")
def list_cameras(session: SessionDep) -> list[CameraInfo]:
    return camera_infos(session)


_FILE_BODY = {"requestBody": {"required": True, "description": "a camera file, JSON or YAML: one camera in our "
                              "layout ({sensor_id, intrinsics: {K, distortion, width_px, height_px}, "
                              "T_world_camera}) or OpenCV's calibration output (camera_matrix, "
                              "distortion_coefficients, image_width, image_height), or many in ours under "
                              "`cameras` (a list, or a mapping sensor id → camera)",
                              "content": {t: {"schema": {"type": "string"}} for t in
                                          ("application/json", "application/yaml", "text/plain")}}}


@router.post("/import", openapi_extra=_FILE_BODY,
             responses={404: {"description": "a camera of the file is not a registered sensor"},
                        422: {"description": "the file cannot be read (names the field)"}})
async def import_camera_file(
    request: Request, session: SessionDep, hub: HubDep, _: AdminDep,
    sensor_id: Annotated[SensorId | None, Query(description="for a one-camera file that names none")] = None,
) -> list[CameraInfo]:
    """Intrinsics replace the stored ones; the file's poses become a new active calibration version."""
    text = (await request.body()).decode("utf-8", errors="replace")
    try:
        entries = parse_camera_files(text, sensor_id)
        version = import_cameras(session, entries)
    except CameraFileError as e:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(e)) from None
    except UnknownCamerasError as e:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"not registered sensors: {e.args[0]}") from None
    session.commit()  # the hub reads the new state through its own session
    if version is not None:
        hub.calibration_changed()
    else:
        hub.reload_cameras()
    return [_found(camera_info(session, e.sensor_id), e.sensor_id) for e in entries]


@router.get("/{sensor_id}/file", response_class=Response,
            responses={404: {"description": "unknown camera"}, 409: {"description": "no intrinsics yet"}})
def get_camera_file(sensor_id: SensorId, session: SessionDep,
                    format: Annotated[FileFormat, Query()] = "json") -> Response:  # noqa: A002 (the API's name)
    """The camera's file in our layout: intrinsics and the active pose."""
    info = _found(camera_info(session, sensor_id), sensor_id)
    if info.intrinsics is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"camera {sensor_id!r} has no intrinsics yet")
    text = export_camera_file(sensor_id, info.intrinsics, info.extrinsics, format)
    return Response(text, media_type=MEDIA_TYPE[format],
                    headers={"Content-Disposition": f'attachment; filename="{sensor_id}.{format}"'})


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
