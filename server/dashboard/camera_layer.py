"""Cameras as frustums at T_world_camera, labelled with the sensor id and coloured by status."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import viser
from numpy.typing import NDArray

from api.camera import CameraModel
from server.dashboard.geometry import frustum_fov_aspect, pose_wxyz_position
from server.dashboard.palette import Rgb, status_rgb

FRUSTUM_SCALE_M = 0.3
FRUSTUM_THICKNESS_PX = 3.0


@dataclass
class _DrawnCamera:
    frustum: viser.CameraFrustumHandle
    label: viser.LabelHandle
    T_world_camera: NDArray[np.float64]
    fov_rad: float
    aspect: float
    rgb: Rgb
    text: str


class CameraLayer:
    """Owns the nodes under `root`: one frustum per camera with a label child."""

    def __init__(self, scene: viser.SceneApi, root: str = "/cameras") -> None:
        self._scene = scene
        self.root = root
        self.frame = scene.add_frame(root, show_axes=False)
        self._drawn: dict[str, _DrawnCamera] = {}

    def node_name(self, sensor_id: str) -> str:
        return f"{self.root}/{sensor_id}"

    def drawn_ids(self) -> set[str]:
        return set(self._drawn)

    def rgb(self, sensor_id: str) -> Rgb:
        return self._drawn[sensor_id].rgb

    def update(self, cameras: Mapping[str, CameraModel], sensor_status: Mapping[str, str]) -> None:
        """Draw `cameras`; a sensor without a status entry is shown offline."""
        for sensor_id in self._drawn.keys() - cameras.keys():
            self._drawn.pop(sensor_id).frustum.remove()  # removes its label child too
        for sensor_id, camera in cameras.items():
            status = sensor_status.get(sensor_id, "offline")
            self._draw(sensor_id, camera, status_rgb(status), f"{sensor_id} ({status})")

    def _draw(self, sensor_id: str, camera: CameraModel, rgb: Rgb, text: str) -> None:
        fov_rad, aspect = frustum_fov_aspect(camera.intrinsics)
        drawn = self._drawn.get(sensor_id)
        if drawn is None:
            wxyz, position = pose_wxyz_position(camera.T_world_camera)
            name = self.node_name(sensor_id)
            frustum = self._scene.add_camera_frustum(
                name, fov=fov_rad, aspect=aspect, scale=FRUSTUM_SCALE_M,
                thickness=FRUSTUM_THICKNESS_PX, thickness_units="screen", color=rgb,
                wxyz=wxyz, position=position,
            )
            label = self._scene.add_label(f"{name}/label", text, anchor="bottom-center")
            self._drawn[sensor_id] = _DrawnCamera(
                frustum, label, camera.T_world_camera.copy(), fov_rad, aspect, rgb, text
            )
            return
        if not np.array_equal(drawn.T_world_camera, camera.T_world_camera):
            drawn.frustum.wxyz, drawn.frustum.position = pose_wxyz_position(camera.T_world_camera)
            drawn.T_world_camera = camera.T_world_camera.copy()
        if (fov_rad, aspect) != (drawn.fov_rad, drawn.aspect):
            drawn.frustum.fov, drawn.frustum.aspect = fov_rad, aspect
            drawn.fov_rad, drawn.aspect = fov_rad, aspect
        if rgb != drawn.rgb:
            drawn.frustum.color = rgb
            drawn.rgb = rgb
        if text != drawn.text:
            drawn.label.text = text
            drawn.text = text
