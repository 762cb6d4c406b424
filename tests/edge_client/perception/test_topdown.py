import numpy as np
import pytest

from api.joints import N_COCO
from api.messages import Feedback, FeedbackPerson
from edge_client.perception.candidate_fusion import CandidateSigmaModel, detection_heatmap_at, fuse_candidates
from edge_client.perception.candidates import TopDownCandidates
from edge_client.perception.feedback_fusion import CHI2_2D_99, FeedbackSettings
from edge_client.perception.topdown import TopDownPerception, TopDownSettings, heatmap_px
from edge_client.sources.base import SourceFrame

BOX = np.array([100.0, 50.0, 196.0, 306.0])  # 96×256 px → 5 image px per heatmap px


def person(rng, K=3):
    uv = np.stack([rng.uniform(110, 190, (N_COCO, K)), rng.uniform(60, 300, (N_COCO, K))], axis=-1)
    conf = np.sort(rng.uniform(0.0, 1.0, (N_COCO, K)), axis=1)[:, ::-1].copy()
    return TopDownCandidates(box_px=BOX.copy(), score=0.9, uv_px=uv, conf=conf)


def fb_of(uv, conf=0.9, occluded=None, box=BOX, t=5.0):
    p = FeedbackPerson(track_id=3, box_px=list(box), uv_px=np.asarray(uv).tolist(),
                       cov_px2=[[9.0, 0.0, 9.0]] * N_COCO, confidence=[conf] * N_COCO,
                       occluded=occluded or [False] * N_COCO)
    return Feedback(frameset_id=0, capture_time_s=t, source_capture_time_s=t, server_time_s=t, persons=[p])


def frame(dets, t=5.0):
    return SourceFrame(frame_index=0, capture_time_s=t, payload=dets)


def test_heatmap_px_scale():
    assert heatmap_px(BOX) == pytest.approx(1.25 * 256 / 64)


def test_identity_without_feedback_is_plain_top1():
    rng = np.random.default_rng(1)
    dets = [person(rng), person(rng)]
    perc = TopDownPerception()
    plain = perc.perceive(frame(dets), None)
    stale = perc.perceive(frame(dets, t=9.0), fb_of(dets[0].uv_px[:, 0] + 50, t=5.0))
    for out in (plain, stale[: len(dets)]):
        for d, p in zip(dets, out, strict=True):
            top = d.conf[:, 0]
            exp_conf = np.where(top >= 0.3, top, 0.0)
            np.testing.assert_allclose(p.confidence, exp_conf, atol=1e-6)
            np.testing.assert_allclose(p.uv_px, d.uv_px[:, 0], atol=1e-4)
    assert len(plain) == 2


def test_feedback_picks_the_candidate_it_supports_which_keeps_its_own_confidence():
    rng = np.random.default_rng(2)
    d = person(rng)
    d.conf[:, 0], d.conf[:, 1] = 0.6, 0.5  # top-1 is candidate 0, feedback sits on candidate 1
    out = TopDownPerception().perceive(frame([d]), fb_of(d.uv_px[:, 1]))
    assert len(out) == 1
    np.testing.assert_allclose(out[0].uv_px, d.uv_px[:, 1], atol=1e-3)
    # Its fused score won the choice; the backend gets the detector's 0.5, not its own prediction back.
    np.testing.assert_allclose(out[0].confidence, 0.5, atol=1e-6)


def test_occluded_joint_confidence_raised_by_feedback():
    rng = np.random.default_rng(3)
    d = person(rng)
    d.conf[9] = [0.1, 0.05, 0.0]  # left wrist barely seen: invalid without feedback
    target = np.array([150.0, 200.0])
    uv_fb = d.uv_px[:, 0].copy()
    uv_fb[9] = target
    occ = [False] * N_COCO
    occ[9] = True
    no_fb = TopDownPerception().perceive(frame([d]), None)[0]
    with_fb = TopDownPerception().perceive(frame([d]), fb_of(uv_fb, conf=0.8, occluded=occ))[0]
    assert no_fb.confidence[9] == 0.0
    assert with_fb.confidence[9] == pytest.approx(0.8, abs=1e-3)
    np.testing.assert_allclose(with_fb.uv_px[9], target, atol=1e-3)
    # Without the occlusion flag the feedback peak itself becomes the winning candidate.
    not_occ = TopDownPerception(FeedbackSettings()).perceive(frame([d]), fb_of(uv_fb, conf=0.8))[0]
    np.testing.assert_allclose(not_occ.uv_px[9], target, atol=1e-3)
    assert not_occ.confidence[9] > 0.3


def test_unmatched_feedback_person_is_added_with_scaled_confidence():
    rng = np.random.default_rng(4)
    d = person(rng)
    far = np.array([600.0, 50.0, 700.0, 300.0])
    uv = np.tile([650.0, 150.0], (N_COCO, 1))
    out = TopDownPerception().perceive(frame([d]), fb_of(uv, conf=0.9, box=far))
    assert len(out) == 2
    np.testing.assert_allclose(out[1].confidence, 0.45, atol=1e-3)
    off = TopDownPerception(TopDownSettings(feedback=FeedbackSettings(add_unmatched=False)))
    assert len(off.perceive(frame([d]), fb_of(uv, conf=0.9, box=far))) == 1


def test_candidate_model_and_fusion_without_feedback_is_exact():
    m = CandidateSigmaModel(sigma1_px=10.0, sigma_max_px=40.0)
    np.testing.assert_allclose(m.sigma([1.0, 0.5, 0.1, 0.0]), [10.0, 20.0, 33.333333, 33.333333], rtol=1e-6)
    uv = np.array([[0.0, 0.0], [30.0, 0.0]])
    c = np.array([0.8, 0.4])
    h = detection_heatmap_at(np.array([[0.0, 0.0], [10.0, 0.0]]), uv, c, m.sigma(c))
    assert h[0] == pytest.approx(0.8)
    assert h[1] == pytest.approx(0.8 * np.exp(-0.5 * 100 / 12.5**2))
    f = fuse_candidates(uv, c, m.sigma(c), np.zeros((1, 2)), np.ones((1, 3)), np.array([False]),
                        0.15, 0.75, 1.5, 10.0)
    np.testing.assert_allclose(f.score, c)
    assert f.fb_score[0] == 0.0


def test_feedback_peak_recovers_only_undetected_joints_with_the_feedback_covariance():
    rng = np.random.default_rng(5)
    d = person(rng)
    d.conf[:, 0], d.conf[:, 1], d.conf[:, 2] = 0.7, 0.0, 0.0
    d.conf[9] = [0.1, 0.0, 0.0]  # left wrist: no usable candidate
    uv_fb = d.uv_px[:, 0] + 80.0  # the prediction disagrees with every detection
    out = TopDownPerception().perceive(frame([d]), fb_of(uv_fb))[0]
    detected = np.arange(N_COCO) != 9
    # A detected joint stays the detection with its own spread (σ from c = 0.7) …
    np.testing.assert_allclose(np.array(out.uv_px)[detected], d.uv_px[detected, 0], atol=1e-3)
    hm = heatmap_px(BOX)
    sigma = CandidateSigmaModel(sigma1_px=2.0 * hm, sigma_max_px=10.0 * hm).sigma(0.7)
    np.testing.assert_allclose(np.array(out.cov_px2)[detected, 0], sigma**2, rtol=1e-3)
    # … the undetected one is recovered at the feedback with the feedback covariance (+ floor).
    np.testing.assert_allclose(out.uv_px[9], uv_fb[9], atol=1e-3)
    assert out.confidence[9] > 0.3
    assert out.cov_px2[9][0] == pytest.approx(9.0 + 1.5 * hm**2, rel=1e-3)


def _flag(*joints):
    return [j in joints for j in range(N_COCO)]


def test_flagged_joint_with_a_far_hallucinated_detection_takes_the_feedback():
    rng = np.random.default_rng(6)
    d = person(rng)
    d.conf[:, 0], d.conf[:, 1], d.conf[:, 2] = 0.9, 0.0, 0.0
    d.conf[9, 0] = 0.45  # hallucinated wrist behind a desk, moderate confidence …
    uv_fb = d.uv_px[:, 0].copy()
    uv_fb[9] = d.uv_px[9, 0] + [150.0, 120.0]  # … far from where the backend sees it
    for gate in (0.0, CHI2_2D_99):  # the default (every flag wins) and the gated rule
        out = TopDownPerception(FeedbackSettings(occlusion_gate_chi2=gate)).perceive(
            frame([d]), fb_of(uv_fb, conf=0.8, occluded=_flag(9)))[0]
        np.testing.assert_allclose(out.uv_px[9], uv_fb[9], atol=1e-3)
        assert out.confidence[9] == pytest.approx(0.8, abs=1e-3)
    unflagged = TopDownPerception().perceive(frame([d]), fb_of(uv_fb, conf=0.8))[0]
    np.testing.assert_allclose(unflagged.uv_px[9], d.uv_px[9, 0], atol=1e-3)  # without the flag: the detection


def test_gated_flagged_joint_whose_detection_agrees_is_fused_as_if_unflagged():
    rng = np.random.default_rng(7)
    d = person(rng)
    d.conf[:, 0], d.conf[:, 1], d.conf[:, 2] = 0.9, 0.2, 0.0
    uv_fb = d.uv_px[:, 0] + [4.0, -3.0]  # a visible wrist, falsely flagged: detection and feedback agree
    gated = TopDownPerception(FeedbackSettings(occlusion_gate_chi2=CHI2_2D_99))
    flagged = gated.perceive(frame([d]), fb_of(uv_fb, conf=0.8, occluded=_flag(9, 10)))[0]
    plain = TopDownPerception().perceive(frame([d]), fb_of(uv_fb, conf=0.8))[0]
    np.testing.assert_allclose(flagged.uv_px, plain.uv_px, atol=1e-9)
    np.testing.assert_allclose(flagged.confidence, plain.confidence, atol=1e-9)
    np.testing.assert_allclose(flagged.cov_px2, plain.cov_px2, atol=1e-9)
    np.testing.assert_allclose(flagged.uv_px[9], d.uv_px[9, 0], atol=1e-3)
    # Gate off: the false flag replaces the good detection with the prediction.
    strict = TopDownPerception(FeedbackSettings(occlusion_gate_chi2=0.0))
    np.testing.assert_allclose(strict.perceive(frame([d]), fb_of(uv_fb, conf=0.8, occluded=_flag(9)))[0].uv_px[9],
                               uv_fb[9], atol=1e-3)


def test_a_person_without_candidates_gives_an_empty_percept_with_and_without_feedback():
    empty = TopDownCandidates(box_px=BOX.copy(), score=0.9, uv_px=np.zeros((N_COCO, 0, 2)), conf=np.zeros((N_COCO, 0)))
    for fb in (None, fb_of(np.full((N_COCO, 2), 150.0))):
        out = TopDownPerception().perceive(frame([empty]), fb)
        assert len(out) >= 1 and np.all(np.asarray(out[0].confidence) >= 0.0)
    assert np.all(np.asarray(TopDownPerception().perceive(frame([empty]), None)[0].confidence) == 0.0)
