"""The semantic voxel map: summary, voxel export (binary or PLY), snapshots, prior import."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from api.rest import FloorMapPrior, MapInfo, MapSnapshotCreate, MapSnapshotInfo, PriorImported
from api.semantics import INDOOR_CLASSES
from server.deps import AdminDep, HubDep, SessionDep
from server.mapping.ply import PlyError
from server.mapping.prior import floor_map_voxels, load_floor_map, ply_voxels
from server.mapping.service import MappingService
from server.store.maps import get_map_snapshot, list_map_snapshots
from server.store.models import MapSnapshotRow

router = APIRouter(prefix="/map", tags=["map"])

# Binary voxel export: little-endian records of x, y, z (float32, voxel centre, world m),
# class id (uint8) and its probability (uint8, × 255).
VOXEL_RECORD = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("class_id", "u1"), ("prob", "u1")])


def map_info(service: MappingService) -> MapInfo:
    centers, _, _ = service.occupied_voxels()
    vmap, stats = service.map, service.stats
    return MapInfo(
        voxel_m=vmap.voxel_m, voxels=vmap.n_voxels, occupied=len(centers),
        prior=int(vmap.prior[: vmap.n_voxels].sum()),
        bounds_min_m=centers.min(axis=0).tolist() if len(centers) else None,
        bounds_max_m=centers.max(axis=0).tolist() if len(centers) else None,
        classes=service.class_counts(), class_names=list(INDOOR_CLASSES),
        clouds_integrated=stats.clouds, points_integrated=stats.points, clouds_dropped=stats.dropped)


@router.get("")
async def get_map(hub: HubDep) -> MapInfo:
    return await run_in_threadpool(map_info, hub.mapping)


@router.get("/voxels", responses={200: {"content": {"application/octet-stream": {}, "application/x-ply": {}}}})
async def get_voxels(hub: HubDep, format: Literal["binary", "ply"] = "binary") -> Response:
    """Occupied voxels. binary: 14-byte records (x, y, z float32 m; class id; probability × 255)."""
    if format == "ply":
        return Response(await run_in_threadpool(hub.mapping.export_ply), media_type="application/x-ply")
    centers, cls, conf = await run_in_threadpool(hub.mapping.occupied_voxels)
    rec = np.empty(len(centers), VOXEL_RECORD)
    rec["x"], rec["y"], rec["z"] = centers.T
    rec["class_id"], rec["prob"] = cls, np.round(np.clip(conf, 0, 1) * 255)
    return Response(rec.tobytes(), media_type="application/octet-stream",
                    headers={"X-Voxel-Size-M": str(hub.mapping.map.voxel_m)})


def _info(row: MapSnapshotRow) -> MapSnapshotInfo:
    return MapSnapshotInfo(id=row.id, name=row.name, created_at=row.created_at.isoformat(), meta=row.meta)


@router.post("/snapshots", status_code=status.HTTP_201_CREATED)
async def create_snapshot(body: MapSnapshotCreate, hub: HubDep, session: SessionDep, _: AdminDep) -> MapSnapshotInfo:
    """Save the live map now (compressed) in the store."""
    snapshot_id = await run_in_threadpool(hub.mapping.snapshot, body.name)
    row = get_map_snapshot(session, snapshot_id)
    assert row is not None
    return _info(row)


@router.get("/snapshots")
def get_snapshots(session: SessionDep) -> list[MapSnapshotInfo]:
    """Newest first."""
    return [_info(r) for r in list_map_snapshots(session)]


@router.get("/snapshots/{snapshot_id}/voxels.ply", responses={
    200: {"content": {"application/x-ply": {}}}, 404: {"description": "unknown snapshot"}})
async def download_snapshot(snapshot_id: int, hub: HubDep) -> Response:
    """One stored snapshot's occupied voxels as PLY (coloured by class), without restoring it."""
    ply = await run_in_threadpool(hub.mapping.snapshot_ply, snapshot_id)
    if ply is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown map snapshot {snapshot_id}")
    return Response(ply, media_type="application/x-ply",
                    headers={"Content-Disposition": f'attachment; filename="map-snapshot-{snapshot_id}.ply"'})


@router.post("/snapshots/{snapshot_id}/restore", responses={404: {"description": "unknown snapshot"}})
async def restore_snapshot(snapshot_id: int, hub: HubDep, _: AdminDep) -> MapInfo:
    if not await run_in_threadpool(hub.mapping.restore, snapshot_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"unknown map snapshot {snapshot_id}")
    return await run_in_threadpool(map_info, hub.mapping)


@router.post("/prior/floor_map", responses={404: {"description": "no such map file"}})
async def import_floor_map(body: FloorMapPrior, hub: HubDep, _: AdminDep) -> PriorImported:
    """Extrude a 2D floor map (map_server YAML + image, a path on the server) to the wall height."""
    path = Path(body.map_yaml_path)
    if not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no map file {body.map_yaml_path!r}")
    fm = await run_in_threadpool(load_floor_map, path)
    T = None if body.T_world_map is None else np.asarray(body.T_world_map, dtype=np.float64)
    if T is not None and T.shape != (3, 3):
        raise HTTPException(422, "T_world_map must be 3×3")
    with hub.mapping.lock:
        keys, classes = floor_map_voxels(fm, hub.mapping.map, body.wall_height_m, T, body.with_floor)
        hub.mapping.map.add_prior(keys, classes)
    return PriorImported(voxels=int(keys.size))


@router.post("/prior/ply", responses={422: {"description": "not a readable PLY"}})
async def import_ply(request: Request, hub: HubDep, _: AdminDep) -> PriorImported:
    """Request body: a PLY point cloud of the building in the world frame (optional `label`)."""
    data = await request.body()
    try:
        with hub.mapping.lock:
            keys, classes = ply_voxels(data, hub.mapping.map)
            hub.mapping.map.add_prior(keys, classes)
    except PlyError as e:
        raise HTTPException(422, str(e)) from None
    return PriorImported(voxels=int(keys.size))
