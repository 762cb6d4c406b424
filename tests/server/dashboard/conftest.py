"""Fixtures shared by the 3D view's tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from server.dashboard import Dashboard


@pytest.fixture
def dashboard() -> Iterator[Dashboard]:
    """A started 3D view on a free loopback port, stopped after the test."""
    dash = Dashboard(host="127.0.0.1", port=0)
    dash.start()
    try:
        yield dash
    finally:
        dash.stop()
