"""A running calibration run's estimates: per camera a second, thin frustum (magenta) at the run's
current pose, a wireframe sphere whose radius is the position σ, and a label with both σ.

The run's state is read at most once a second (MAX_RATE_HZ) on the dashboard's feeder thread (the
read waits for the run's lock, at most one optimisation cycle; fusion never waits for it). The
nodes go as soon as a read finds no running run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
import viser
from numpy.typing import NDArray

from api.camera import CameraModel
from api.rest import CalibrationRunState, CameraCalibrationState
from server.dashboard.camera_layer import FRUSTUM_SCALE_M
from server.dashboard.geometry import frustum_fov_aspect, pose_wxyz_position
from server.dashboard.palette import Rgb

MAX_RATE_HZ: Final = 1.0
ESTIMATE_RGB: Final[Rgb] = (200, 40, 200)  # magenta: no status or track colour uses it
ESTIMATE_THICKNESS_PX: Final = 1.0
# A camera the run cannot place yet has a huge σ; its sphere is capped so it does not fill the view.
MAX_SIGMA_SPHERE_M: Final = 2.0
DEFAULT_FOV_RAD: Final = math.radians(60.0)  # a camera the view has no lens for
DEFAULT_ASPECT: Final = 4.0 / 3.0

RunSource = Callable[[], CalibrationRunState | None]


@dataclass
class _Drawn:
    frame: viser.FrameHandle
    label: viser.LabelHandle
    sphere: viser.IcosphereHandle | None
    T_world_camera: NDArray[np.float64]
    sphere_radius_m: float | None
    text: str


def sphere_radius_m(sigma_position_m: float) -> float | None:
    """Radius of a camera's σ sphere (None: no finite σ to show)."""
    if not math.isfinite(sigma_position_m) or sigma_position_m <= 0:
        return None
    return round(min(sigma_position_m, MAX_SIGMA_SPHERE_M), 3)  # mm steps: no redraw for noise


def estimate_text(cam: CameraCalibrationState) -> str:
    if not cam.constrained:
        return f"{cam.sensor_id} run: {cam.reason or 'unconstrained'}"
    return f"{cam.sensor_id} run σ {cam.sigma_position_m:.3f} m / {cam.sigma_rotation_deg:.2f}°"


class CalibrationLayer:
    """Owns `root`: per camera of the running run a frame with a frustum, σ sphere and label."""

    def __init__(self, scene: viser.SceneApi, source: RunSource | None, root: str = "/calibration_run",
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._scene = scene
        self._source = source
        self._clock = clock
        self.root = root
        self.frame = scene.add_frame(root, show_axes=False)
        self._drawn: dict[str, _Drawn] = {}
        self._next_read_s = -math.inf
        self.reads = 0
        self.run_id: int | None = None

    def drawn_ids(self) -> set[str]:
        return set(self._drawn)

    def node_name(self, sensor_id: str) -> str:
        return f"{self.root}/{sensor_id}"

    def poll(self) -> tuple[bool, CalibrationRunState | None]:
        """(due, state): read the running run's state if a read is due (≤ MAX_RATE_HZ)."""
        if self._source is None:
            return False, None
        now_s = self._clock()
        if now_s < self._next_read_s:
            return False, None
        self._next_read_s = now_s + 1.0 / MAX_RATE_HZ
        self.reads += 1
        return True, self._source()

    def draw(self, run: CalibrationRunState | None, cameras: Mapping[str, CameraModel]) -> None:
        """Show `run`'s estimates (None or not running: remove them all)."""
        estimates = {c.sensor_id: c for c in run.cameras} if run is not None and run.status == "running" else {}
        self.run_id = run.run_id if estimates and run is not None else None
        for sid in self._drawn.keys() - estimates.keys():
            self._drawn.pop(sid).frame.remove()  # its children go with it
        for sid, cam in estimates.items():
            self._draw_camera(cam, cameras.get(sid))

    def _draw_camera(self, cam: CameraCalibrationState, camera: CameraModel | None) -> None:
        T = cam.extrinsics.matrix()
        radius = sphere_radius_m(cam.sigma_position_m)
        text = estimate_text(cam)
        name = self.node_name(cam.sensor_id)
        drawn = self._drawn.get(cam.sensor_id)
        if drawn is None:
            wxyz, position = pose_wxyz_position(T)
            frame = self._scene.add_frame(name, show_axes=False, wxyz=wxyz, position=position)
            fov, aspect = frustum_fov_aspect(camera.intrinsics) if camera is not None else (
                DEFAULT_FOV_RAD, DEFAULT_ASPECT)
            self._scene.add_camera_frustum(
                f"{name}/frustum", fov=fov, aspect=aspect, scale=FRUSTUM_SCALE_M,
                thickness=ESTIMATE_THICKNESS_PX, thickness_units="screen", color=ESTIMATE_RGB)
            label = self._scene.add_label(f"{name}/label", text, anchor="top-center")
            drawn = _Drawn(frame, label, None, T.copy(), None, text)
            self._drawn[cam.sensor_id] = drawn
            self._set_sphere(drawn, name, radius)
            return
        if not np.array_equal(drawn.T_world_camera, T):
            drawn.frame.wxyz, drawn.frame.position = pose_wxyz_position(T)
            drawn.T_world_camera = T.copy()
        if radius != drawn.sphere_radius_m:
            self._set_sphere(drawn, name, radius)
        if text != drawn.text:
            drawn.label.text = text
            drawn.text = text

    def _set_sphere(self, drawn: _Drawn, name: str, radius: float | None) -> None:
        if drawn.sphere is not None:
            drawn.sphere.remove()
            drawn.sphere = None
        if radius is not None:
            drawn.sphere = self._scene.add_icosphere(
                f"{name}/sigma", radius=radius, color=ESTIMATE_RGB, subdivisions=2, wireframe=True,
                opacity=0.5, cast_shadow=False, receive_shadow=False)
        drawn.sphere_radius_m = radius
