from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from api.rest import CalibrationVersionInfo
from server.deps import AdminDep, HubDep, SessionDep
from server.store.calibrations import (
    UnknownCalibrationError,
    activate_calibration,
    calibration_info,
    list_calibrations,
)

router = APIRouter(prefix="/calibrations", tags=["calibrations"])


@router.get("")
def get_calibrations(session: SessionDep) -> list[CalibrationVersionInfo]:
    return [calibration_info(row) for row in list_calibrations(session)]


@router.post("/{version}/activate", responses={404: {"description": "unknown version"}})
async def activate(version: int, session: SessionDep, hub: HubDep, _: AdminDep) -> CalibrationVersionInfo:
    """Make a stored version active (also the rollback); cameras switch without a restart."""
    try:
        row = activate_calibration(session, version)
    except UnknownCalibrationError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown calibration version {version}") from None
    session.commit()
    hub.calibration_changed()
    return calibration_info(row)
