"""Echo: 2D joints that are the backend's own feedback are recognised and not triangulated."""

from __future__ import annotations

import numpy as np
from fusion_synth import frameset_for, ring_cameras, scene_bodies, walkers

from api.joints import N_COCO
from api.messages import Feedback, Percepts, PersonPercept
from server.fusion.detections import stack_detections
from server.fusion.echo import echo_mask, sent_keys
from server.fusion.pipeline import FusionPipeline, FusionSettings
from server.fusion.types import Frameset, View


def test_echo_mask_matches_float32_copies_joint_by_joint() -> None:
    rng = np.random.default_rng(0)
    sent = rng.uniform(0, 1000, (2, N_COCO, 2))
    det = np.stack([sent[1].astype(np.float32).astype(np.float64), sent[0] + 0.5])
    det[0, 3] = sent[0, 3]  # joint 3 of person 0: still a feedback point, but not of joint 3 of 1
    det[0, 4] = sent[0, 5]  # a feedback point of another joint is not an echo of this one
    m = echo_mask(det, sent_keys(sent))
    expected = np.ones(N_COCO, bool)
    expected[4] = False
    np.testing.assert_array_equal(m[0], expected)
    assert not m[1].any()
    assert not echo_mask(det, sent_keys(np.zeros((0, N_COCO, 2)))).any()
    unsent = sent.copy()
    unsent[1, 2] = np.nan  # a joint not sent matches nothing
    assert not echo_mask(det, sent_keys(unsent))[0, 2]


def _echo_frameset(feedback: dict[str, Feedback], frame: int, t: float) -> Frameset:
    """Every sensor reports exactly the feedback it was sent (a sensor that only echoes)."""
    views = {}
    for sid, fb in feedback.items():
        persons = [PersonPercept(box_px=p.box_px, score=0.9, uv_px=p.uv_px, confidence=p.confidence,
                                 cov_px2=p.cov_px2) for p in fb.persons]
        views[sid] = View(sid, Percepts(frame_index=frame, capture_time_s=t, persons=persons), t)
    return Frameset(frameset_id=frame, capture_time_s=t, views=views)


def _run(ignore_echo: bool) -> tuple[int, int, int]:
    """Track age (hits) before and after an all-echo frameset, and the echo count detected."""
    cams = ring_cameras(4)
    ws = walkers(1)
    rng = np.random.default_rng(1)
    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=1, ignore_echo=ignore_echo))
    dt = 1 / 30
    out = None
    for k in range(6):
        fs = frameset_for(cams, scene_bodies(ws, k * dt)[:, :N_COCO], k * dt, k, rng)
        out = pipe.process(fs, cams, dict.fromkeys(cams, dt), k * dt)
    assert out is not None and len(out.scene.persons) == 1
    hits = out.scene.persons[0].age_frames
    echo = _echo_frameset(out.feedback, 6, 6 * dt)
    n_echo = int(pipe.echo.mask(stack_detections(echo, cams)).sum())
    after = pipe.process(echo, cams, dict.fromkeys(cams, dt), 6 * dt)
    return hits, after.scene.persons[0].age_frames if after.scene.persons else -1, n_echo


def test_pipeline_does_not_count_its_own_feedback_as_an_observation() -> None:
    hits, after, n_echo = _run(ignore_echo=True)
    assert n_echo >= 4 * 12  # most joints of the person in all four views
    assert after == hits  # the echo frameset is no observation of the track
    hits_off, after_off, _ = _run(ignore_echo=False)
    assert after_off == hits_off + 1  # without the filter the prediction re-enters as a measurement
