from __future__ import annotations

from fastapi import APIRouter

from api.rest import SceneState
from server.deps import HubDep

router = APIRouter(tags=["scene"])


@router.get("/scene")
async def get_scene(hub: HubDep) -> SceneState:
    """The latest fused scene (frameset_id -1 before the first frameset)."""
    return hub.scene
