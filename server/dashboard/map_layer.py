"""The semantic voxel map: one point per occupied voxel, a voxel wide, coloured by its class
(api.semantics.CLASS_COLORS).

Hidden by default and cheap while hidden: nothing is read from the map nor sent. While shown it
redraws at most once a second (MAX_RATE_HZ), and only when the map changed since the last draw
(its `version`), so an idle map costs one integer comparison per dashboard update.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable
from typing import Final, Protocol

import numpy as np
import viser
from numpy.typing import NDArray

from api.semantics import CLASS_COLORS

MAX_RATE_HZ: Final = 1.0
CLASS_RGB: Final = np.asarray(CLASS_COLORS, dtype=np.uint8)  # (C, 3)


class MapSource(Protocol):
    """What the layer reads (server.mapping.service.MappingService is one)."""

    @property
    def version(self) -> Hashable:
        """Changes whenever the map does; cheap to read."""
        ...

    @property
    def voxel_m(self) -> float: ...

    def occupied_voxels(self) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float32]]:
        """Centres (N, 3) world m, classes (N,), class confidence (N,)."""
        ...


def voxel_colors(class_ids: NDArray[np.int64]) -> NDArray[np.uint8]:
    """(N, 3) RGB of voxel classes (N,)."""
    return CLASS_RGB[np.asarray(class_ids, dtype=np.int64)]


class MapLayer:
    """Owns `root` and one point-cloud child, replaced on each redraw."""

    def __init__(self, scene: viser.SceneApi, source: MapSource | None, root: str = "/map",
                 visible: bool = False, clock: Callable[[], float] = time.monotonic) -> None:
        self._scene = scene
        self._source = source
        self._clock = clock
        self.root = root
        self.frame = scene.add_frame(root, show_axes=False, visible=visible)
        self.handle: viser.PointCloudHandle | None = None
        self.drawn_version: Hashable | None = None
        self.draws = 0
        self._next_draw_s = -np.inf

    def update(self) -> bool:
        """Redraw if shown, due and changed; True when it redrew."""
        if self._source is None or not self.frame.visible:
            return False
        now_s = self._clock()
        if now_s < self._next_draw_s or self._source.version == self.drawn_version:
            return False
        self._next_draw_s = now_s + 1.0 / MAX_RATE_HZ
        version = self._source.version
        centres, class_ids, _ = self._source.occupied_voxels()
        if self.handle is not None:
            self.handle.remove()
            self.handle = None
        if len(centres):
            self.handle = self._scene.add_point_cloud(
                f"{self.root}/voxels", centres.astype(np.float32), voxel_colors(class_ids),
                point_size=float(self._source.voxel_m), point_shape="square", point_shading="flat")
        self.drawn_version = version
        self.draws += 1
        return True
