
import numpy as np

from api.joints import BODY25_TO_COCO17, N_COCO
from api.messages import Feedback, FeedbackPerson
from edge_client.perception.bottomup import (
    BODY25_LIMBS,
    BottomUpPerception,
    BottomUpSettings,
    assemble_persons,
    cross_person_evidence,
)
from edge_client.perception.candidates import BottomUpCandidates
from edge_client.perception.feedback_fusion import CHI2_2D_99, FeedbackSettings
from edge_client.sources.base import SourceFrame

TEMPLATE = np.array([
    (100, 50), (100, 90), (80, 90), (70, 130), (65, 170), (120, 90), (130, 130), (135, 170), (100, 180),
    (90, 180), (88, 240), (88, 300), (110, 180), (112, 240), (112, 300), (95, 45), (105, 45), (90, 50),
    (110, 50), (118, 310), (122, 308), (108, 305), (82, 310), (78, 308), (92, 305),
], dtype=float)
SHIFT = np.array([300.0, 20.0])
L_WRIST_B25, L_WRIST_COCO = 7, 9


def two_people(drop_wrist_of_first=False):
    """Two persons; odd joint types list person 2 first, to exercise candidate indexing."""
    pos = [TEMPLATE, TEMPLATE + SHIFT]
    order = []
    uv, conf = [], []
    for t in range(25):
        who = [1, 0] if t % 2 else [0, 1]
        if drop_wrist_of_first and t == L_WRIST_B25:
            who = [w for w in who if w != 0]
        order.append(who)
        uv.append(np.array([pos[w][t] for w in who]))
        conf.append(np.full(len(who), 0.8))
    paf = [np.array([[0.8 if wa == wb else 0.1 for wb in order[b]] for wa in order[a]]).reshape(
        len(order[a]), len(order[b])) for a, b in BODY25_LIMBS]
    return BottomUpCandidates(uv_px=uv, conf=conf, paf=paf, limbs=BODY25_LIMBS)


def coco_of(b25):
    return b25[list(BODY25_TO_COCO17)]


def frame(c, t=1.0):
    return SourceFrame(frame_index=0, capture_time_s=t, payload=c)


def feedback_for(uv_coco, t=1.0, occluded=None):
    box = [*uv_coco.min(axis=0), *uv_coco.max(axis=0)]
    p = FeedbackPerson(track_id=7, box_px=box, uv_px=uv_coco.tolist(),
                       cov_px2=[[16.0, 0.0, 16.0]] * N_COCO, confidence=[0.9] * N_COCO,
                       occluded=occluded or [False] * N_COCO)
    return Feedback(frameset_id=0, capture_time_s=t, source_capture_time_s=t, server_time_s=t, persons=[p])


def by_x(persons):
    return sorted(persons, key=lambda p: p.box_px[0])


def test_assembles_two_people_without_feedback():
    out = by_x(BottomUpPerception().perceive(frame(two_people()), None))
    assert len(out) == 2
    for p, shift in zip(out, [np.zeros(2), SHIFT], strict=True):
        np.testing.assert_allclose(p.uv_px, coco_of(TEMPLATE + shift), atol=1e-3)
        np.testing.assert_allclose(p.confidence, 0.8, atol=1e-3)
        lo, hi = coco_of(TEMPLATE + shift).min(0), coco_of(TEMPLATE + shift).max(0)
        np.testing.assert_allclose(p.box_px, [*lo, *hi], atol=1e-3)


def test_assembly_drops_small_subsets():
    score = [np.array([0.9]), np.array([0.9])]
    aff = [np.array([[0.9]])]
    assert assemble_persons(score, aff, ((0, 1),), n_types=2, min_parts=3).shape == (0, 2)
    assert assemble_persons(score, aff, ((0, 1),), n_types=2, min_parts=2).tolist() == [[0, 0]]


def test_feedback_recovers_a_missed_joint_without_duplicating_the_person():
    c = two_people(drop_wrist_of_first=True)
    plain = by_x(BottomUpPerception().perceive(frame(c), None))
    assert len(plain) == 2 and plain[0].confidence[L_WRIST_COCO] == 0.0
    fb = feedback_for(coco_of(TEMPLATE) + 2.0)
    fused = by_x(BottomUpPerception().perceive(frame(c), fb))
    assert len(fused) == 2
    p = fused[0]
    np.testing.assert_allclose(p.uv_px[L_WRIST_COCO], TEMPLATE[L_WRIST_B25] + 2.0, atol=1e-3)
    assert p.confidence[L_WRIST_COCO] > 0.3
    # The other joints the feedback explains report their own confidence (the raise ranked them; it
    # is the backend's own prediction) unless the fused score is asked for; the other person untouched.
    others = [j for j in range(N_COCO) if j != L_WRIST_COCO]
    np.testing.assert_allclose(np.array(p.confidence)[others], np.array(plain[0].confidence)[others])
    raised = by_x(BottomUpPerception(BottomUpSettings(report_fused_conf=True)).perceive(frame(c), fb))[0]
    assert np.all(np.array(raised.confidence)[others] > np.array(plain[0].confidence)[others])
    np.testing.assert_allclose(fused[1].confidence, plain[1].confidence)
    # Stale feedback changes nothing.
    stale = by_x(BottomUpPerception().perceive(frame(c, t=3.0), fb))
    np.testing.assert_allclose([q.confidence for q in stale], [q.confidence for q in plain])


def test_hidden_feedback_person_is_added():
    c = two_people()
    fb = feedback_for(coco_of(TEMPLATE + np.array([600.0, 0.0])))
    out = by_x(BottomUpPerception().perceive(frame(c), fb))
    assert len(out) == 3
    np.testing.assert_allclose(out[2].confidence, 0.45, atol=1e-3)
    np.testing.assert_allclose(out[2].uv_px, coco_of(TEMPLATE + np.array([600.0, 0.0])), atol=1e-3)



L_KNEE_B25, L_ANKLE_B25, L_ANKLE_COCO = 13, 14, 15


def test_feedback_resolves_a_limb_the_image_links_to_the_neighbours_joint():
    c = two_people()
    l = BODY25_LIMBS.index((L_KNEE_B25, L_ANKLE_B25))
    knees = c.uv_px[L_KNEE_B25][:, 0].argsort()  # candidate index of person 0's, person 1's knee
    ankles = c.uv_px[L_ANKLE_B25][:, 0].argsort()
    paf = np.full((2, 2), 0.1)
    paf[knees[0], ankles[1]] = 0.85  # person 0's knee links to person 1's ankle a little more …
    paf[knees[0], ankles[0]] = paf[knees[1], ankles[1]] = 0.8  # … than to its own
    c.paf[l] = paf
    plain = by_x(BottomUpPerception().perceive(frame(c), None))
    np.testing.assert_allclose(plain[0].uv_px[L_ANKLE_COCO], TEMPLATE[L_ANKLE_B25] + SHIFT, atol=1e-3)
    one = feedback_for(coco_of(TEMPLATE) + 2.0)
    other = feedback_for(coco_of(TEMPLATE + SHIFT) + 2.0)
    both = one.model_copy(update={"persons": [*one.persons, *other.persons]})
    fused = by_x(BottomUpPerception().perceive(frame(c), both))
    assert len(fused) == 2
    for p, shift in zip(fused, [np.zeros(2), SHIFT], strict=True):
        np.testing.assert_allclose(p.uv_px[L_ANKLE_COCO], TEMPLATE[L_ANKLE_B25] + shift, atol=1e-3)
    # Without the veto (the image affinity and the max rule alone) the wrong limb stays.
    unfused = BottomUpPerception(BottomUpSettings(link_veto=False))
    np.testing.assert_allclose(by_x(unfused.perceive(frame(c), both))[0].uv_px[L_ANKLE_COCO],
                               TEMPLATE[L_ANKLE_B25] + SHIFT, atol=1e-3)


def test_a_weak_candidate_near_a_feedback_joint_is_not_reported_as_confident():
    c = two_people()
    c.conf[L_ANKLE_B25] = np.full(2, 0.2)  # both ankles below the part threshold
    fb = feedback_for(coco_of(TEMPLATE) + 2.0)
    out = by_x(BottomUpPerception().perceive(frame(c), fb))
    # The feedback explains person 0's ankle (so no feedback peak replaces it) but the detection
    # stays what the detector said: below the threshold, not sent.
    assert out[0].confidence[L_ANKLE_COCO] == 0.0
    fused = by_x(BottomUpPerception(BottomUpSettings(report_fused_conf=True)).perceive(frame(c), fb))
    assert fused[0].confidence[L_ANKLE_COCO] == 1.0
    np.testing.assert_allclose(fused[0].uv_px[L_ANKLE_COCO], TEMPLATE[L_ANKLE_B25], atol=1e-3)


def test_gated_flagged_joint_whose_detection_agrees_is_fused_as_if_unflagged():
    c = two_people()
    occ = [j == L_WRIST_COCO for j in range(N_COCO)]
    uv_fb = coco_of(TEMPLATE) + 2.0  # a visible wrist, falsely flagged
    gated = BottomUpPerception(BottomUpSettings(feedback=FeedbackSettings(occlusion_gate_chi2=CHI2_2D_99)))
    flagged = by_x(gated.perceive(frame(c), feedback_for(uv_fb, occluded=occ)))
    plain = by_x(BottomUpPerception().perceive(frame(c), feedback_for(uv_fb)))
    assert len(flagged) == len(plain) == 2
    for f, p in zip(flagged, plain, strict=True):
        np.testing.assert_allclose(f.uv_px, p.uv_px, atol=1e-9)
        np.testing.assert_allclose(f.confidence, p.confidence, atol=1e-9)
        np.testing.assert_allclose(f.cov_px2, p.cov_px2, atol=1e-9)
    np.testing.assert_allclose(flagged[0].uv_px[L_WRIST_COCO], TEMPLATE[L_WRIST_B25], atol=1e-3)
    # Without the gate (the default) the detection is dropped and the prediction taken at its confidence.
    strict = BottomUpPerception()
    s = by_x(strict.perceive(frame(c), feedback_for(uv_fb, occluded=occ)))[0]
    np.testing.assert_allclose(s.uv_px[L_WRIST_COCO], uv_fb[L_WRIST_COCO], atol=1e-3)
    assert abs(s.confidence[L_WRIST_COCO] - 0.9) < 1e-3


def test_flagged_joint_with_a_far_weakly_linked_detection_takes_the_feedback():
    c = two_people()
    i = c.uv_px[L_WRIST_B25][:, 0].argmin()  # the first person's wrist candidate
    c.uv_px[L_WRIST_B25][i] = TEMPLATE[L_WRIST_B25] + [90.0, 60.0]  # hallucinated, far off …
    for l, (_, b) in enumerate(BODY25_LIMBS):  # … with weak limb evidence
        if b == L_WRIST_B25:
            c.paf[l][:, i] = np.minimum(c.paf[l][:, i], 0.2)
    occ = [j == L_WRIST_COCO for j in range(N_COCO)]
    uv_fb = coco_of(TEMPLATE) + 2.0
    for gate in (0.0, CHI2_2D_99):  # the default (every flag wins) and the gated rule
        perc = BottomUpPerception(BottomUpSettings(feedback=FeedbackSettings(occlusion_gate_chi2=gate)))
        out = by_x(perc.perceive(frame(c), feedback_for(uv_fb, occluded=occ)))[0]
        np.testing.assert_allclose(out.uv_px[L_WRIST_COCO], uv_fb[L_WRIST_COCO], atol=1e-3)
        assert abs(out.confidence[L_WRIST_COCO] - 0.9) < 1e-3


def test_cross_person_evidence_is_the_outer_product_over_different_persons():
    rng = np.random.default_rng(11)
    for P in (1, 2, 4):
        a, b = rng.random((3, 5, P)), rng.random((3, 4, P))
        a[0, 0] = b[0, 0] = 0.7  # ties between persons
        brute = (a[:, :, None, :, None] * b[:, None, :, None, :] * (1.0 - np.eye(P))).max(axis=(-1, -2))
        np.testing.assert_array_equal(cross_person_evidence(a, b), brute)
    assert cross_person_evidence(np.zeros((2, 0, 3)), np.ones((2, 4, 3))).shape == (2, 0, 4)
