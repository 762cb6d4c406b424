"""The voxel-map layer: class colours, a toggle, nothing read while hidden, ≤ 1 Hz and only on change."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from numpy.typing import NDArray

from api.semantics import CHAIR, CLASS_COLORS, FLOOR, WALL
from server.dashboard import Dashboard
from server.dashboard.map_layer import MAX_RATE_HZ, voxel_colors
from server.dashboard.synthetic import ring_cameras, walking_scene
from server.mapping.service import MappingService


class CountingSource:
    """A MapSource that counts how often the layer reads the map."""

    def __init__(self, service: MappingService) -> None:
        self.service = service
        self.reads = 0

    @property
    def version(self) -> object:
        return self.service.version

    @property
    def voxel_m(self) -> float:
        return self.service.voxel_m

    def occupied_voxels(self) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float32]]:
        self.reads += 1
        return self.service.occupied_voxels()


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _add_voxels(service: MappingService, x0: float) -> None:
    """A 3 × 3 patch of wall voxels at x0, as a prior (occupied at once)."""
    xyz = np.array([[x0, 0.05 + 0.1 * j, 1.0 + 0.1 * k] for j in range(3) for k in range(3)])
    with service.lock:
        service.map.add_prior(service.map.keys_of(xyz), np.full(len(xyz), WALL))


@pytest.fixture
def drawn() -> Iterator[tuple[Dashboard, CountingSource, Clock]]:
    source = CountingSource(MappingService())
    dashboard = Dashboard(port=0, map_source=source)
    dashboard.start()
    clock = Clock()
    dashboard.map._clock = clock
    try:
        yield dashboard, source, clock
    finally:
        dashboard.stop()


def test_voxels_take_their_class_colour() -> None:
    rgb = voxel_colors(np.array([FLOOR, CHAIR, WALL]))
    assert rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, np.array([CLASS_COLORS[FLOOR], CLASS_COLORS[CHAIR], CLASS_COLORS[WALL]]))


def test_hidden_layer_reads_nothing_and_shown_layer_redraws_at_most_once_a_second_on_change(
        drawn: tuple[Dashboard, CountingSource, Clock]) -> None:
    dashboard, source, clock = drawn
    cameras, scene = ring_cameras(3), walking_scene(0, 0.0)
    _add_voxels(source.service, 1.05)
    assert "voxel map" in dashboard.panel.toggles and not dashboard.map.frame.visible
    dashboard.update(cameras, scene, {})
    assert source.reads == 0 and dashboard.map.handle is None  # hidden by default: free

    dashboard.panel.show_layer("voxel map", True)
    dashboard.update(cameras, scene, {})
    assert source.reads == 1 and dashboard.map.handle is not None
    assert len(dashboard.map.handle.points) == 9
    np.testing.assert_array_equal(dashboard.map.handle.colors[0], CLASS_COLORS[WALL])

    clock.t += 5.0
    dashboard.update(cameras, scene, {})
    assert source.reads == 1  # unchanged map: no redraw, however late

    _add_voxels(source.service, 2.05)
    dashboard.update(cameras, scene, {})
    assert source.reads == 2 and len(dashboard.map.handle.points) == 18  # changed: redrawn

    _add_voxels(source.service, 3.05)
    clock.t += 0.5 / MAX_RATE_HZ
    dashboard.update(cameras, scene, {})
    assert source.reads == 2  # changed, but the last draw was less than a second ago
    clock.t += 0.6 / MAX_RATE_HZ
    dashboard.update(cameras, scene, {})
    assert source.reads == 3 and len(dashboard.map.handle.points) == 27

    dashboard.panel.show_layer("voxel map", False)
    _add_voxels(source.service, 4.05)
    clock.t += 10.0
    dashboard.update(cameras, scene, {})
    assert source.reads == 3


def test_no_map_no_layer() -> None:
    dashboard = Dashboard(port=0)
    dashboard.start()
    try:
        assert "voxel map" not in dashboard.panel.toggles
        dashboard.update(ring_cameras(2), walking_scene(0, 0.0), {})
        assert dashboard.map.handle is None
    finally:
        dashboard.stop()
