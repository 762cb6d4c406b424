"""A sensor's hello: its intrinsics replace the stored ones, and a replaced import is logged."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from server_factories import INTRINSICS, hello

from api.camera import Intrinsics
from server.auth import SensorTokenCache
from server.ingest.session import admit
from server.store.cameras import camera_info, upsert_camera
from server.store.db import make_engine, make_session_factory, session_scope
from server.store.migrate import upgrade_to_head

TOKEN = "token-of-cam1-0123456789"


def test_the_hello_wins_over_imported_intrinsics_and_says_so(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    url = f"sqlite:///{tmp_path / 'store.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    factory = make_session_factory(engine)
    cache = SensorTokenCache()
    with caplog.at_level(logging.WARNING, logger="server.ingest.session"):
        admit(factory, hello("cam1"), TOKEN, True, cache)  # first hello: registers, stores its lens
        admit(factory, hello("cam1"), TOKEN, True, cache)  # the same lens again: nothing to say
        assert "camera_intrinsics_replaced" not in caplog.text
        imported = Intrinsics(K=[[900.0, 0, 320.0], [0, 900.0, 240.0], [0, 0, 1]], width_px=640, height_px=480)
        with session_scope(factory) as s:
            upsert_camera(s, "cam1", intrinsics=imported)  # an admin's import or PUT
        admit(factory, hello("cam1"), TOKEN, True, cache)
    assert "camera_intrinsics_replaced sensor=cam1" in caplog.text
    with session_scope(factory) as s:
        info = camera_info(s, "cam1")
        assert info is not None and info.intrinsics == INTRINSICS
    engine.dispose()
