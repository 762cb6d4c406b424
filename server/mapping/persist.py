"""Map snapshots: the map's arrays compressed into one blob (numpy .npz, deflate) for SQLite."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from server.mapping.voxels import SemanticVoxelMap
from server.store.db import session_scope
from server.store.maps import get_map_snapshot, list_map_snapshots, save_map_snapshot

FORMAT = "smartedge-voxels-1"


def to_blob(vmap: SemanticVoxelMap) -> bytes:
    n = vmap.n_voxels
    buf = io.BytesIO()
    np.savez_compressed(buf, format=np.array(FORMAT), voxel_m=np.array(vmap.voxel_m), origin_m=vmap.origin_m,
                        keys=vmap.keys(), seen=vmap.seen[:n], occ=vmap.occ[:n], state=vmap.state[:n],
                        prior=vmap.prior[:n], logp=vmap.logp[:n])
    return buf.getvalue()


def from_blob(blob: bytes) -> SemanticVoxelMap:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        if str(z["format"]) != FORMAT:
            raise ValueError(f"snapshot format {z['format']!s} is not {FORMAT}")
        keys = z["keys"]
        vmap = SemanticVoxelMap(float(z["voxel_m"]), z["logp"].shape[1], max(1024, keys.size),
                                origin_m=z["origin_m"])
        rows = vmap.insert(keys)
        vmap.seen[rows], vmap.occ[rows], vmap.state[rows] = z["seen"], z["occ"], z["state"]
        vmap.prior[rows], vmap.logp[rows] = z["prior"], z["logp"]
    return vmap


def meta_of(vmap: SemanticVoxelMap) -> dict[str, Any]:
    return {"format": FORMAT, "voxel_m": vmap.voxel_m, "voxels": vmap.n_voxels,
            "occupied": int(vmap.occupied().sum()), "prior": int(vmap.prior[: vmap.n_voxels].sum()),
            "scans": vmap.scans}


def save_snapshot(factory: sessionmaker[Session], vmap: SemanticVoxelMap, name: str) -> int:
    blob = to_blob(vmap)
    with session_scope(factory) as session:
        return save_map_snapshot(session, name, blob, {**meta_of(vmap), "bytes": len(blob)})


def load_snapshot(factory: sessionmaker[Session], snapshot_id: int | None = None) -> SemanticVoxelMap | None:
    """The snapshot `snapshot_id`, or the newest one; None when there is none."""
    with session_scope(factory) as session:
        if snapshot_id is None:
            rows = list_map_snapshots(session)
            row = rows[0] if rows else None
        else:
            row = get_map_snapshot(session, snapshot_id)
        return None if row is None else from_blob(row.blob)
