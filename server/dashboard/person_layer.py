"""Fused persons: skeleton line segments and an id label per track, plus short pelvis trails."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import viser
from numpy.typing import NDArray

from api.rest import Person3D
from server.dashboard.geometry import (
    joints_array,
    label_position,
    polyline_segments,
    skeleton_segments,
    trail_anchor,
)
from server.dashboard.palette import track_rgb
from server.dashboard.trails import DEFAULT_TRAIL_WINDOW_S, TrailHistory

BONE_THICKNESS_PX = 4.0
TRAIL_THICKNESS_PX = 2.0


class _Segments:
    """One line-segments node whose segment count may change; empty means hidden, not removed.

    viser needs at least one segment at creation, so the node is created on first non-empty draw.
    """

    def __init__(self, scene: viser.SceneApi, name: str, rgb: tuple[int, int, int], thickness_px: float):
        self._scene, self.name, self._rgb, self._thickness_px = scene, name, rgb, thickness_px
        self.handle: viser.LineSegmentsHandle | None = None
        self._points: NDArray[np.float32] = np.zeros((0, 2, 3), dtype=np.float32)

    def draw(self, segments: NDArray[np.float32]) -> None:
        if np.array_equal(segments, self._points):
            return
        self._points = segments
        if self.handle is None:
            if len(segments):
                self.handle = self._scene.add_line_segments(
                    self.name, segments, self._rgb, thickness=self._thickness_px, thickness_units="screen"
                )
            return
        if len(segments):
            self.handle.points = segments  # uniform colour, so the count may change freely
        self.handle.visible = len(segments) > 0

    def remove(self) -> None:
        if self.handle is not None:
            self.handle.remove()
            self.handle = None


@dataclass
class _DrawnPerson:
    group: viser.FrameHandle  # removing it removes bones and label
    bones: _Segments
    label: viser.LabelHandle
    label_xyz_m: NDArray[np.float64] | None
    trail: _Segments


class PersonLayer:
    """Owns `skeleton_root` (bones + labels, one group per track) and `trail_root` (one trail per track)."""

    def __init__(
        self,
        scene: viser.SceneApi,
        skeleton_root: str = "/skeletons",
        trail_root: str = "/trails",
        trail_window_s: float = DEFAULT_TRAIL_WINDOW_S,
    ) -> None:
        self._scene = scene
        self.skeleton_root, self.trail_root = skeleton_root, trail_root
        self.skeleton_frame = scene.add_frame(skeleton_root, show_axes=False)
        self.trail_frame = scene.add_frame(trail_root, show_axes=False)
        self._trails = TrailHistory(trail_window_s)
        self._drawn: dict[int, _DrawnPerson] = {}

    def group_name(self, track_id: int) -> str:
        return f"{self.skeleton_root}/track_{track_id}"

    def trail_name(self, track_id: int) -> str:
        return f"{self.trail_root}/track_{track_id}"

    def drawn_ids(self) -> set[int]:
        return set(self._drawn)

    def trail_points(self, track_id: int) -> NDArray[np.float64]:
        """Trail positions of one track, oldest first, shape (M, 3)."""
        return self._trails.points(track_id)

    def update(self, persons: Sequence[Person3D], time_s: float, new_frame: bool) -> None:
        """Draw `persons` at `time_s`; trails only grow when `new_frame` (a repeated frameset is a no-op)."""
        xyz_by_track = {p.track_id: joints_array(p.joints_xyz_m) for p in persons}
        for track_id in self._drawn.keys() - xyz_by_track.keys():
            self._remove(track_id)
        if new_frame:
            for track_id, xyz in xyz_by_track.items():
                anchor = trail_anchor(xyz)
                if anchor is not None:
                    self._trails.add(track_id, time_s, anchor)
            self._trails.advance(time_s)
        for track_id, xyz in xyz_by_track.items():
            self._draw(track_id, xyz)

    def _draw(self, track_id: int, xyz_world_m: NDArray[np.float64]) -> None:
        drawn = self._drawn.get(track_id) or self._add(track_id)
        drawn.bones.draw(skeleton_segments(xyz_world_m))
        drawn.trail.draw(polyline_segments(self._trails.points(track_id)))
        label_xyz_m = label_position(xyz_world_m)
        if label_xyz_m is None:
            drawn.label.visible = False
        elif drawn.label_xyz_m is None or not np.array_equal(label_xyz_m, drawn.label_xyz_m):
            drawn.label.position = label_xyz_m
            drawn.label.visible = True
        drawn.label_xyz_m = label_xyz_m

    def _add(self, track_id: int) -> _DrawnPerson:
        rgb = track_rgb(track_id)
        name = self.group_name(track_id)
        group = self._scene.add_frame(name, show_axes=False)
        label = self._scene.add_label(
            f"{name}/label", f"id {track_id}", anchor="bottom-center", visible=False
        )
        drawn = _DrawnPerson(
            group=group,
            bones=_Segments(self._scene, f"{name}/bones", rgb, BONE_THICKNESS_PX),
            label=label,
            label_xyz_m=None,
            trail=_Segments(self._scene, self.trail_name(track_id), rgb, TRAIL_THICKNESS_PX),
        )
        self._drawn[track_id] = drawn
        return drawn

    def _remove(self, track_id: int) -> None:
        drawn = self._drawn.pop(track_id)
        drawn.group.remove()  # cascades to bones and label
        drawn.trail.remove()
        self._trails.forget(track_id)
