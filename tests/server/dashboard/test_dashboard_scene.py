"""A real viser server on a free port: the scene nodes the dashboard creates, changes and removes."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from api.rest import Person3D, SceneState
from server.dashboard import Dashboard
from server.dashboard.geometry import SKELETON_EDGES, frustum_fov_aspect
from server.dashboard.palette import STATUS_RGB, track_rgb
from server.dashboard.synthetic import SYNTHETIC_INTRINSICS, person_at, ring_cameras, walking_scene

STATUS = {"cam0": "live", "cam1": "stale", "cam2": "error"}


def viser_nodes(dash: Dashboard) -> set[str]:
    # viser's own registry of live scene nodes (private, but it is the ground truth a browser gets).
    return set(dash.server.scene._handle_from_node_name)


def messages_queued(dash: Dashboard) -> int:
    # Every scene/GUI message viser would send to browsers passes through this counter.
    return dash.server._websock_server.get_message_buffer().message_counter


def test_cameras_and_persons_become_scene_nodes(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    dashboard.update(cameras, walking_scene(1, 0.0), STATUS)
    dashboard.update(cameras, walking_scene(2, 0.1), STATUS)

    nodes = viser_nodes(dashboard)
    assert dashboard.port > 0
    assert {"/floor", "/cameras", "/skeletons", "/trails"} <= nodes
    for sensor_id in cameras:
        assert {f"/cameras/{sensor_id}", f"/cameras/{sensor_id}/label"} <= nodes
    for track_id in (1, 2):
        group = f"/skeletons/track_{track_id}"
        assert {group, f"{group}/bones", f"{group}/label", f"/trails/track_{track_id}"} <= nodes
    assert dashboard.cameras.drawn_ids() == set(cameras)
    assert dashboard.persons.drawn_ids() == {1, 2}

    handles = dashboard.server.scene._handle_from_node_name
    frustum = handles["/cameras/cam1"]
    np.testing.assert_allclose(frustum.position, cameras["cam1"].T_world_camera[:3, 3])
    assert frustum.fov == pytest.approx(frustum_fov_aspect(SYNTHETIC_INTRINSICS)[0])
    assert frustum.color == STATUS_RGB["stale"]
    assert handles["/cameras/cam1/label"].text == "cam1 (stale)"

    bones = handles["/skeletons/track_2/bones"]
    assert bones.points.shape == (len(SKELETON_EDGES), 2, 3)
    assert tuple(bones.colors.tolist()) == track_rgb(2)
    assert handles["/skeletons/track_2/label"].text == "id 2"
    assert handles["/trails/track_1"].points.shape == (1, 2, 3)  # two pelvis samples, one segment


def test_a_person_that_disappears_loses_its_nodes_and_its_trail(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    for k in range(3):
        dashboard.update(cameras, walking_scene(k, 0.1 * k), STATUS)
    assert len(dashboard.persons.trail_points(2)) == 3

    dashboard.update(cameras, walking_scene(3, 0.3, track_ids=(1,)), STATUS)

    nodes = viser_nodes(dashboard)
    assert not {n for n in nodes if "track_2" in n}
    assert {"/skeletons/track_1/bones", "/trails/track_1"} <= nodes
    assert dashboard.persons.drawn_ids() == {1}
    assert len(dashboard.persons.trail_points(2)) == 0
    assert len(dashboard.persons.trail_points(1)) == 4


def test_a_status_change_recolours_only_that_camera(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    dashboard.update(cameras, walking_scene(1, 0.0), STATUS)
    before = messages_queued(dashboard)

    dashboard.update(cameras, walking_scene(1, 0.0), {**STATUS, "cam1": "live"})

    handles = dashboard.server.scene._handle_from_node_name
    assert handles["/cameras/cam1"].color == STATUS_RGB["live"] == dashboard.cameras.rgb("cam1")
    assert handles["/cameras/cam0"].color == STATUS_RGB["live"]
    assert handles["/cameras/cam2"].color == STATUS_RGB["error"]
    # The frustum colour, its label text and the panel's sensor read-out; nothing else.
    assert messages_queued(dashboard) - before == 3

    dashboard.update(cameras, walking_scene(1, 0.0), {"cam0": "live"})
    assert handles["/cameras/cam2"].color == STATUS_RGB["offline"]  # no status entry = offline


def test_repeating_a_state_sends_nothing(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    scene = walking_scene(5, 1.0)
    dashboard.update(cameras, scene, STATUS)
    before = messages_queued(dashboard)
    for _ in range(5):
        # Fresh but equal objects, as the hub would pass them.
        dashboard.update(ring_cameras(3), SceneState.model_validate(scene.model_dump()), dict(STATUS))
    assert messages_queued(dashboard) == before
    assert len(dashboard.persons.trail_points(1)) == 1  # the same frameset does not grow the trail


def test_moving_a_camera_and_removing_another(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    dashboard.update(cameras, walking_scene(1, 0.0), STATUS)
    moved = dict(ring_cameras(4))  # cam0..cam2 sit elsewhere on a 4-ring
    del moved["cam2"], moved["cam3"]
    dashboard.update(moved, walking_scene(2, 0.1), STATUS)

    handles = dashboard.server.scene._handle_from_node_name
    np.testing.assert_allclose(handles["/cameras/cam1"].position, moved["cam1"].T_world_camera[:3, 3])
    assert "/cameras/cam2" not in handles and "/cameras/cam2/label" not in handles
    assert dashboard.cameras.drawn_ids() == {"cam0", "cam1"}


def test_unknown_joints_hide_bones_and_label_without_removing_the_person(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    dashboard.update(cameras, walking_scene(1, 0.0, track_ids=(4,)), STATUS)
    blind = Person3D(track_id=4, joints_xyz_m=[None] * 19)
    dashboard.update(cameras, SceneState(frameset_id=2, capture_time_s=0.1, persons=[blind]), STATUS)

    handles = dashboard.server.scene._handle_from_node_name
    assert not handles["/skeletons/track_4/bones"].visible
    assert not handles["/skeletons/track_4/label"].visible

    partial = person_at(4, 0.0, 0.0)
    assert partial.joints_xyz_m[9] is not None
    partial.joints_xyz_m[9] = None  # l_wrist
    dashboard.update(cameras, SceneState(frameset_id=3, capture_time_s=0.2, persons=[partial]), STATUS)
    assert handles["/skeletons/track_4/bones"].visible
    assert handles["/skeletons/track_4/bones"].points.shape == (len(SKELETON_EDGES) - 1, 2, 3)


def test_a_person_first_seen_without_joints_gets_its_bones_later(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    blind = Person3D(track_id=9, joints_xyz_m=[None] * 19)
    dashboard.update(cameras, SceneState(frameset_id=1, capture_time_s=0.0, persons=[blind]), STATUS)
    assert "/skeletons/track_9/bones" not in viser_nodes(dashboard)
    dashboard.update(cameras, walking_scene(2, 0.1, track_ids=(9,)), STATUS)
    assert "/skeletons/track_9/bones" in viser_nodes(dashboard)


def test_panel_readouts_and_layer_toggles(dashboard: Dashboard) -> None:
    dashboard.update(ring_cameras(3), walking_scene(42, 1.25), STATUS)
    readouts = dashboard.panel.readouts()
    assert readouts["frameset"] == "42"
    assert readouts["persons"] == "2"
    assert readouts["fusion (ms)"] == "1.5"
    assert readouts["sensors"] == "1 live, 1 stale, 1 error"

    handles = dashboard.server.scene._handle_from_node_name
    for layer, node in (("cameras", "/cameras"), ("skeletons", "/skeletons"), ("trails", "/trails")):
        assert dashboard.panel.toggles[layer].value and handles[node].visible
        dashboard.panel.show_layer(layer, False)
        assert not handles[node].visible and not dashboard.panel.toggles[layer].value
    # Updates keep drawing into hidden layers and do not re-show them.
    dashboard.update(ring_cameras(3), walking_scene(43, 1.3), STATUS)
    assert not handles["/skeletons"].visible


def test_unknown_status_is_refused_before_drawing(dashboard: Dashboard) -> None:
    with pytest.raises(ValueError, match="'dead'"):
        dashboard.update(ring_cameras(3), walking_scene(1, 0.0), {"cam0": "dead"})
    assert dashboard.cameras.drawn_ids() == set()
    assert dashboard.persons.drawn_ids() == set()


def test_updates_from_other_threads_take_turns(dashboard: Dashboard) -> None:
    cameras = ring_cameras(3)
    errors: list[BaseException] = []

    def hammer(offset: int) -> None:
        try:
            for k in range(30):
                dashboard.update(cameras, walking_scene(offset + k, 0.01 * k), STATUS)
        except BaseException as exc:  # reported to the test thread below
            errors.append(exc)

    threads = [threading.Thread(target=hammer, args=(1000 * i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert dashboard.persons.drawn_ids() == {1, 2}


def test_lifecycle_errors_are_explicit() -> None:
    dash = Dashboard(port=0)
    with pytest.raises(RuntimeError, match="not started"):
        dash.update(ring_cameras(1), walking_scene(1, 0.0), {})
    dash.start()
    try:
        with pytest.raises(RuntimeError, match="already started"):
            dash.start()
    finally:
        dash.stop()
    dash.stop()  # idempotent
    with pytest.raises(RuntimeError, match="not started"):
        dash.update(ring_cameras(1), walking_scene(1, 0.0), {})
