"""A running calibration run's estimates in the 3D view: thin frustums with σ spheres and labels,
read at most once a second, gone when no run is active."""

from __future__ import annotations

import numpy as np

from api.camera import Extrinsics
from api.rest import CalibrationRunState, CameraCalibrationState
from server.dashboard import Dashboard
from server.dashboard.calibration_layer import MAX_RATE_HZ, MAX_SIGMA_SPHERE_M, sphere_radius_m
from server.dashboard.synthetic import ring_cameras, walking_scene


def _state(x_m: float, status: str = "running") -> CalibrationRunState:
    cams = []
    for i, sid in enumerate(("cam_0", "cam_1")):
        T = np.eye(4)
        T[:3, 3] = [x_m + i, 1.0, 2.0]
        cams.append(CameraCalibrationState(sensor_id=sid, extrinsics=Extrinsics.from_matrix(T),
                                           sigma_position_m=0.05 * (i + 1), sigma_rotation_deg=1.0,
                                           observations=10, constrained=True))
    return CalibrationRunState(run_id=3, status=status, reference_camera="cam_0", elapsed_s=1.0,  # type: ignore[arg-type]
                               framesets_seen=5, framesets_used=5, hypotheses_total=4, hypotheses_queued=0,
                               hypotheses_used=4, cycles=1, converged=False, cameras=cams)


def test_estimates_appear_while_a_run_runs_and_disappear_after() -> None:
    holder: list[CalibrationRunState | None] = [None]
    t = [100.0]
    dash = Dashboard(port=0, calibration_source=lambda: holder[0])
    dash.start()
    try:
        layer = dash.calibration
        layer._clock = lambda: t[0]
        cameras = ring_cameras(2)
        dash.update(cameras, walking_scene(1, 0.0), {})
        assert layer.drawn_ids() == set() and layer.reads == 1
        holder[0] = _state(0.0)
        dash.update(cameras, walking_scene(2, 0.1), {})
        assert layer.reads == 1  # not due yet: ≤ 1 Hz
        t[0] += 1.0 / MAX_RATE_HZ
        dash.update(cameras, walking_scene(3, 0.2), {})
        assert layer.drawn_ids() == {"cam_0", "cam_1"} and layer.run_id == 3
        names = {n for n in dash.server.scene._handle_from_node_name}
        assert {"/calibration_run/cam_0/frustum", "/calibration_run/cam_0/sigma",
                "/calibration_run/cam_1/label"} <= names
        holder[0] = _state(0.5)  # the estimate moves
        t[0] += 1.0
        dash.update(cameras, walking_scene(4, 0.3), {})
        frame = layer._drawn["cam_0"].frame
        assert np.allclose(frame.position, [0.5, 1.0, 2.0])
        holder[0] = _state(0.5, status="stopped")
        t[0] += 1.0
        dash.update(cameras, walking_scene(5, 0.4), {})
        assert layer.drawn_ids() == set() and layer.run_id is None
        holder[0] = _state(0.0)
        t[0] += 1.0
        dash.update(cameras, walking_scene(6, 0.5), {})
        holder[0] = None
        t[0] += 1.0
        dash.update(cameras, walking_scene(7, 0.6), {})
        assert layer.drawn_ids() == set()
        assert not any(n.startswith("/calibration_run/") for n in dash.server.scene._handle_from_node_name)
    finally:
        dash.stop()


def test_sigma_sphere_is_capped_and_skipped_without_a_finite_sigma() -> None:
    assert sphere_radius_m(0.1234) == 0.123
    assert sphere_radius_m(50.0) == MAX_SIGMA_SPHERE_M
    assert sphere_radius_m(float("inf")) is None and sphere_radius_m(0.0) is None


def test_no_source_means_no_reads() -> None:
    dash = Dashboard(port=0)
    dash.start()
    try:
        dash.update(ring_cameras(1), walking_scene(1, 0.0), {})
        assert dash.calibration.reads == 0 and dash.calibration.drawn_ids() == set()
    finally:
        dash.stop()
