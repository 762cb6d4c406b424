"""The web console (web/): its page at `/`, its two static files, and the session check it logs in with.

The page and its script carry no data; everything they show comes from the admin-authenticated API,
so an unauthenticated visitor sees the login form and nothing else.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from api.rest import ConsoleSession
from server.deps import AdminDep, HubDep

WEB_DIR: Final = Path(__file__).resolve().parents[2] / "web"
STATIC_FILES: Final = {"console.js": "text/javascript", "console.css": "text/css"}
# Pages are small and change with the server; always revalidate so an upgrade is picked up.
NO_CACHE: Final = {"Cache-Control": "no-cache"}

router = APIRouter(tags=["console"])


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html", media_type="text/html", headers=NO_CACHE)


@router.get("/console/session", responses={401: {}, 403: {}})
def session(hub: HubDep, _: AdminDep) -> ConsoleSession:
    """200 for the admin token (401 without a token, 403 for another)."""
    return ConsoleSession(viewer_url=hub.dashboard_url)


@router.get("/console/{name}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    media_type = STATIC_FILES.get(name)
    if media_type is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no console file {name!r}")
    return FileResponse(WEB_DIR / name, media_type=media_type, headers=NO_CACHE)
