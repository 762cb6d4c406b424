"""Joints flagged occluded in a view's feedback are left out of that view's triangulation next time."""

from __future__ import annotations

import numpy as np
from fusion_synth import frameset_for, ring_cameras, scene_bodies, standing_body, walkers

from api.joints import J
from server.fusion.detections import stack_detections
from server.fusion.occluded import OccludedJoints, match_to_tracks
from server.fusion.pipeline import FusionPipeline, FusionSettings

WRIST = J["l_wrist"]


def test_match_to_tracks_pairs_each_detection_with_its_own_track_and_gates_strangers() -> None:
    rng = np.random.default_rng(0)
    trk = rng.uniform(0, 100, (2, 17, 2)) + np.array([[[0.0, 0.0]], [[500.0, 0.0]]])
    valid = np.ones((2, 17), bool)
    det = np.stack([trk[1] + 2.0, trk[0] - 1.0, trk[0] + 300.0])  # swapped order, plus a stranger
    out = match_to_tracks(det, np.ones((3, 17), bool), trk, valid)
    assert out.tolist() == [1, 0, -1]
    # too few shared joints: no match
    few = np.zeros((3, 17), bool)
    few[:, :2] = True
    assert match_to_tracks(det, few, trk, valid).tolist() == [-1, -1, -1]


def _pipeline_errors(flag: bool, offset_px: float) -> tuple[float, float, bool, bool]:
    """Three cameras, one still person; from frame 5 the map flags the left wrist occluded in cam00,
    whose detector reports it `offset_px` off (the occluder's edge). Returns the final 3D error of the
    wrist and of the right wrist (m), and whether cam00's wrist / cam01's wrist were dropped."""
    cams = ring_cameras(3, distortion=False)
    body = standing_body()[None, :17]
    rng = np.random.default_rng(4)

    def occlusion(sensor_id: str, xyz: np.ndarray) -> np.ndarray:
        out = np.zeros(xyz.shape[:2], bool)
        if flag and sensor_id == "cam00":
            out[:, WRIST] = True
        return out

    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=1), occlusion=occlusion)
    for f in range(8):
        fs = frameset_for(cams, body, f / 30, f, rng, noise_px=0.3)
        if f >= 5:  # cam00's wrist is now hidden; the detector guesses it off by offset_px
            p = fs.views["cam00"].percepts.persons[0]
            p.uv_px[WRIST] = [p.uv_px[WRIST][0] + offset_px, p.uv_px[WRIST][1]]
        det = pipe.echo.drop(stack_detections(fs, cams))
        dropped = pipe.occluded.mask(det)
        out = pipe.process(fs, cams, {}, f / 30)
    x = np.array(out.scene.persons[0].joints_xyz_m[:17], dtype=np.float64)
    err = np.linalg.norm(x - body[0], axis=-1)
    v0, v1 = (int(np.flatnonzero(det.view == v)[0]) for v in (0, 1))
    return float(err[WRIST]), float(err[J["r_wrist"]]), bool(dropped[v0, WRIST]), bool(dropped[v1, WRIST])


def test_a_joint_flagged_occluded_in_one_view_of_three_is_not_used_there_the_others_triangulate_it() -> None:
    err_flag, other_flag, dropped_cam0, dropped_cam1 = _pipeline_errors(flag=True, offset_px=12.0)
    err_none, other_none, dropped_none, _ = _pipeline_errors(flag=False, offset_px=12.0)
    assert dropped_cam0 and not dropped_cam1 and not dropped_none
    # Without the flag cam00's wrong wrist pulls the triangulation off (measured 5.2 cm for 12 px on
    # one view of three); with it the two other views triangulate the wrist (1.7 mm) as well as the
    # other joints.
    assert err_none > 0.015, err_none
    assert err_flag < 0.01, err_flag
    assert other_flag < 0.01 and other_none < 0.01


def test_flags_are_forgotten_when_stale_or_when_no_joint_is_occluded() -> None:
    cams = ring_cameras(3, distortion=False)
    ws = walkers(1, seed=1)
    rng = np.random.default_rng(0)
    fs = frameset_for(cams, scene_bodies(ws, 0.0)[:, :17], 0.0, 0, rng)
    det = stack_detections(fs, cams)
    uv = det.uv_px[det.view == 0][None]  # (S=1, T=1, 17, 2): the track sits on the detection
    sent = np.ones((1, 1, 17), bool)
    occ = np.zeros((1, 1, 17), bool)
    occ[0, 0, WRIST] = True
    memory = OccludedJoints()
    memory.record(["cam00"], np.array([0.0]), uv, sent, occ)
    assert memory.mask(det)[det.view == 0][0, WRIST]
    memory.max_age_s = -1.0  # every record is now too old
    assert not memory.mask(det).any()
    memory.max_age_s = 1.0
    memory.record(["cam00"], np.array([0.0]), uv, sent, np.zeros_like(occ))
    assert not memory.mask(det).any()
