"""The console's page, files and session check, in-process over the ASGI transport."""

from __future__ import annotations

import asyncio
import re
from collections.abc import Awaitable, Callable

import httpx

from server.app import create_app
from server.routes.console import STATIC_FILES, WEB_DIR
from server.settings import Settings


def run(settings: Settings, body: Callable[[httpx.AsyncClient], Awaitable[None]]) -> None:
    async def main() -> None:
        app = create_app(settings)
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
                await body(c)
    asyncio.run(main())


def test_page_is_served_at_root_and_references_only_served_files(server_settings: Settings) -> None:
    async def body(c: httpx.AsyncClient) -> None:
        r = await c.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        referenced = set(re.findall(r'(?:src|href)="/console/([^"]+)"', r.text))
        assert referenced == set(STATIC_FILES)
        for name, media_type in STATIC_FILES.items():
            f = await c.get(f"/console/{name}")
            assert f.status_code == 200 and f.headers["content-type"].startswith(media_type)
            assert f.text == (WEB_DIR / name).read_text()
    run(server_settings, body)


def test_no_path_outside_the_allowlist(server_settings: Settings) -> None:
    async def body(c: httpx.AsyncClient) -> None:
        for name in ("index.html", "..%2Fpyproject.toml", "nope.js"):
            assert (await c.get(f"/console/{name}")).status_code == 404
    run(server_settings, body)


def test_page_holds_no_data_before_login(server_settings: Settings) -> None:
    """The page is static: the login form plus empty tables that are hidden until the token checks out."""
    async def body(c: httpx.AsyncClient) -> None:
        html = (await c.get("/")).text
        assert "<tbody></tbody>" in html and server_settings.admin_token not in html
        assert re.search(r'<section id="sensors" class="page" hidden>', html)
        assert re.search(r'<nav id="nav" hidden>', html)
    run(server_settings, body)


def test_session_needs_the_admin_token(server_settings: Settings) -> None:
    async def body(c: httpx.AsyncClient) -> None:
        assert (await c.get("/console/session")).status_code == 401
        wrong = {"Authorization": "Bearer not-the-admin-token-000000"}
        assert (await c.get("/console/session", headers=wrong)).status_code == 403
        admin = {"Authorization": f"Bearer {server_settings.admin_token}"}
        ok = await c.get("/console/session", headers=admin)
        assert ok.status_code == 200
        assert ok.json() == {"viewer_url": None}  # no 3D view in these settings
    run(server_settings, body)
