"""End to end on synthetic 4-camera data: MPJPE, stable ids, feedback per sensor."""

from __future__ import annotations

import numpy as np
from fusion_synth import frameset_for, ring_cameras, scene_bodies, walkers

from api.messages import Feedback
from api.rest import SceneState
from server.fusion.pipeline import FusionPipeline, FusionSettings, fuse_offline


def _joints(p) -> np.ndarray:
    return np.array([j if j is not None else [np.nan] * 3 for j in p.joints_xyz_m])


def test_end_to_end_mpjpe_below_2cm_with_small_noise() -> None:
    cams = ring_cameras(4, distortion=True)
    ws = walkers(3, seed=1)
    rng = np.random.default_rng(0)
    frames = [frameset_for(cams, scene_bodies(ws, f / 30)[:, :17], f / 30, f, rng, noise_px=1.0)
              for f in range(45)]
    outs = fuse_offline(frames, cams, FusionSettings(min_hits_to_publish=1))
    errs, ids = [], {}
    for f, out in enumerate(outs):
        SceneState.model_validate(out.scene.model_dump())
        gt = scene_bodies(ws, f / 30)
        assert len(out.scene.persons) == 3
        for p in out.scene.persons:
            X = _joints(p)
            d = np.nanmean(np.linalg.norm(gt - X[None], axis=-1), axis=1)
            g = int(np.argmin(d))
            errs.append(d[g])
            ids.setdefault(g, set()).add(p.track_id)
        assert set(out.feedback) == set(cams)
    assert np.mean(errs) < 0.02
    assert all(len(v) == 1 for v in ids.values()) and len(ids) == 3


def test_feedback_predicts_by_pipeline_delay_and_covers_undetected_persons() -> None:
    cams = ring_cameras(4, distortion=True)
    ws = walkers(2, seed=2)
    rng = np.random.default_rng(1)
    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=1))
    for f in range(20):
        fs = frameset_for(cams, scene_bodies(ws, f / 30)[:, :17], f / 30, f, rng, noise_px=0.5)
        out = pipe.process(fs, cams, {"cam00": 0.2}, f / 30 + 0.01)
    # last frameset: cam01 does not see person 1
    t = 20 / 30
    bodies = scene_bodies(ws, t)[:, :17]
    fs = frameset_for(cams, bodies, t, 20, rng, noise_px=0.5)
    only0 = frameset_for({"cam01": cams["cam01"]}, bodies[:1], t, 20, rng, noise_px=0.5)
    views = dict(fs.views)
    views["cam01"] = only0.views["cam01"]
    fs = type(fs)(frameset_id=20, capture_time_s=t, views=views)
    out = pipe.process(fs, cams, {"cam00": 0.2}, t + 0.01)
    fb0: Feedback = Feedback.model_validate(out.feedback["cam00"].model_dump())
    assert abs(fb0.capture_time_s - (t + 0.2)) < 1e-9
    assert abs(out.feedback["cam02"].capture_time_s - (t + 0.1)) < 1e-9  # default delay
    assert fb0.source_capture_time_s == t and fb0.frameset_id == 20
    assert len(out.feedback["cam01"].persons) == 2  # includes the person cam01 did not detect
    # the projected mean is where the person will be 0.2 s later
    future = scene_bodies(ws, t + 0.2)[:, :17]
    uv_true = cams["cam00"].project(future)
    for p in fb0.persons:
        uv = np.array(p.uv_px)
        ok = np.array(p.confidence) > 0
        err = np.min([np.median(np.linalg.norm(uv[ok] - u[ok], axis=1)) for u in uv_true])
        assert err < 15.0  # px; the limbs swing, the constant-velocity prediction cannot follow all of it


def test_birth_delay_and_occlusion_hook() -> None:
    cams = ring_cameras(4, distortion=False)
    ws = walkers(1, seed=3)
    rng = np.random.default_rng(2)
    calls = []

    def occlusion(sensor_id: str, xyz: np.ndarray) -> np.ndarray:
        calls.append(sensor_id)
        out = np.zeros(xyz.shape[:2], bool)
        out[:, 0] = True
        return out

    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=3), occlusion=occlusion)
    counts = []
    for f in range(4):
        fs = frameset_for(cams, scene_bodies(ws, f / 30)[:, :17], f / 30, f, rng, noise_px=0.5)
        out = pipe.process(fs, cams, {}, f / 30)
        counts.append(len(out.scene.persons))
    assert counts == [0, 0, 1, 1]
    assert sorted(set(calls)) == sorted(cams)
    assert out.feedback["cam00"].persons[0].occluded.tolist()[0] is True


def test_empty_views_unknown_cameras_and_missing_sensors_do_not_break_the_pipeline() -> None:
    from api.messages import Percepts
    from server.fusion.types import Frameset, View

    cams = ring_cameras(3)
    ws = walkers(1, seed=4)
    rng = np.random.default_rng(3)
    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=1))
    empty = Frameset(0, 0.0, {s: View(s, Percepts(frame_index=0, capture_time_s=0.0, persons=[]), 0.0)
                              for s in cams})
    out = pipe.process(empty, cams, {}, 0.0)
    assert out.scene.persons == [] and all(fb.persons == [] for fb in out.feedback.values())
    assert pipe.process(Frameset(1, 0.03, {}), cams, {}, 0.03).scene.persons == []
    fs = frameset_for(cams, scene_bodies(ws, 0.07)[:, :17], 0.07, 2, rng)
    views = dict(fs.views)
    views["stranger"] = View("stranger", views["cam00"].percepts, 0.07)  # no camera model: ignored
    out = pipe.process(Frameset(2, 0.07, views), cams, {}, 0.07)
    assert len(out.scene.persons) == 1 and "stranger" not in out.feedback
