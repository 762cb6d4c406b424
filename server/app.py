"""The app factory: settings, store (migrated at start), hub + pipeline worker, routers."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from api.version import SOFTWARE_VERSION
from server.calibration.run import RunRegistry
from server.fusion.passthrough import PassThroughPipeline
from server.fusion.types import Pipeline
from server.hub import Hub
from server.routes import (
    calibration_runs,
    calibrations,
    cameras,
    console,
    health,
    metrics,
    scene,
    sensors,
    stream,
)
from server.routes import map as map_routes
from server.settings import Settings
from server.store.db import make_engine, make_session_factory
from server.store.migrate import upgrade_to_head
from server.store.runs import RunStore

API_PREFIX = "/api/v1"


def create_app(settings: Settings | None = None, pipeline: Pipeline | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        upgrade_to_head(settings.database_url)
        engine = make_engine(settings.database_url)
        app.state.session_factory = make_session_factory(engine)
        app.state.hub = Hub(settings, app.state.session_factory, pipeline or PassThroughPipeline())
        app.state.calibration_runs = RunRegistry(RunStore(app.state.session_factory))  # with earlier runs
        await app.state.hub.start()
        try:
            yield
        finally:
            await asyncio.to_thread(app.state.calibration_runs.close)  # end calibration child processes
            await app.state.hub.stop()
            engine.dispose()

    app = FastAPI(title="smartedge backend", version=SOFTWARE_VERSION, lifespan=lifespan)
    app.state.settings = settings
    for module in (health, sensors, stream, cameras, scene, map_routes, calibrations, calibration_runs):
        app.include_router(module.router, prefix=API_PREFIX)
    # Outside /api/v1: the console's pages at / and Prometheus's conventional /metrics.
    for module in (console, metrics):
        app.include_router(module.router)
    return app
