"""Bottom-up perception: whole-image BODY25 candidates + limb affinities → COCO-17 PersonPercepts.

Pipeline per frame:
1. Feedback (COCO-17 per fused person) is mapped to BODY25 types: type m[i] takes COCO joint i
   (api.joints.BODY25_TO_COCO17), the neck is the mean of the shoulders and the mid-hip the mean
   of the hips (covariance of a mean of two: (Σa + Σb)/4); the feet have no feedback.
2. Candidates are re-scored with the fusion formula (`candidate_fusion`). Feedback persons are not
   box-matched here: a candidate n and a feedback point p of its type are associated by the
   overlap E_np = exp(−½ dᵀ(Σ_p + σ_n²I)⁻¹d) of the candidate's bump and the feedback Gaussian.
3. Feedback peaks become candidates where no detection explains them (max_n E_np < 0.5). Where a
   detection does, the two peaks would merge into one local maximum of a rendered fused heatmap,
   so the detection (re-scored) stands for both — this is what keeps duplicate persons out.
   Occluded feedback joints drop the detections they explain and always add their peak, scored
   with the feedback confidence; with the optional gate (`FeedbackSettings.occlusion_gate_chi2`,
   off by default) a flagged joint that a detection of its type agrees with under both
   covariances is fused as if unflagged, as in topdown.py. A detection far from a flagged joint
   stays a candidate: without boxes it belongs to no person yet, and assembly decides.
4. Affinity model. Each candidate has a membership to each feedback person: E_np for detections,
   1 for a feedback peak of its own person. Feedback may veto a link, never force one: an image
   affinity becomes A = PAF·(1 − D), D(x, y) = max_{p≠q} m_xp·m_yq, the evidence that two
   different tracked persons hold its two ends (OpenPose's PAF often scores a limb to another
   person's nearby joint as high as the true one: Shelf frame 374, camera 1, knee → the
   neighbour's ankle 1.01, → its own 0.98, greedily taken; re-scoring the candidates cannot help,
   both ankles sit on a feedback joint, each on its own person's). Then A(x, y) = max(A, ρ·M),
   M = max_p m_xp·m_yp, ρ = 0.5 — below typical true PAF scores (0.6–0.9), so image evidence
   wins, but enough to attach a recovered (occluded) joint to its own person; feedback peaks carry
   no image affinity (PAF = 0). Why a veto and not the keypoint formula on the affinity
   (fuse(PAF, M), which boosts links the feedback explains): a boost lets a wrong track state pull
   its own wrong candidate in the next frame and lock in; a veto only removes links the feedback
   says join two persons, and an unexplained candidate keeps its image affinity. Measured on
   Shelf 300–450, offline loop, mean 3D error per Shelf joint against the ground truth (actors 1
   and 3) and PCP, over all 5 cameras, the 5 four-camera and the 10 three-camera subsets (with
   step 6's own confidences): without feedback 50.87 mm (5 cameras), 56.91 mm / PCP 96.30 (mean
   over the 16 sets); max rule alone 50.91 / 56.51 / 96.39; formula 50.67 / 56.76 / 96.31 (18- and
   35-frame lock-ins of a wrist and an ankle in 2 three-camera sets); formula without α (feedback
   only scales the PAF) 50.65 / 56.50 / 96.36 (the same 18-frame wrist run); veto 50.42 / 55.95 /
   96.45 (every four-camera set better than without feedback in mm and ≥ in PCP; PCP 98.67 with
   5 cameras in all). Over 300–600 (no ground truth past 450) the veto's persons per frameset
   differ from those without feedback in 7 of 150 later framesets (459–462, 504, 515–516: one
   fewer, a person only one camera sees, whose track coasts and ends a few frames earlier).
5. Persons are assembled greedily as OpenPose does: per limb in the file's order, connections
   sorted by affinity, each candidate used once per limb, joined to the person holding one end,
   two persons merged when a connection links them and their parts do not overlap, new persons
   started (not from the two redundant ear–shoulder limbs); persons with < 3 parts or a mean
   score < 0.4 dropped (OpenPose's minSubsetCnt / minSubsetScore).
6. BODY25 → COCO-17, confidence threshold 0.30. A detected joint reports its own (unfused)
   confidence: the fused score chose and assembled it, but it was raised by the backend's own
   prediction, which the backend already holds (its tracks initialise and constrain the skeleton).
   Reported, the raise counts that prediction twice, and with the paper's gains (s = 10) any
   candidate within ~1σ of a feedback joint reaches ≥ 1: clipped to 1, every view's joint then
   weighs the same in the triangulation and a sub-threshold candidate near another person's
   feedback joint (Shelf 374, camera 1: the neighbour's ankle at 0.20, 80 px from the truth) is
   triangulated at 1.0. Measured on Shelf 300–450 (offline loop, mean 3D error per Shelf joint
   against the ground truth, actors 1 and 3, with step 4's veto): reporting the fused score
   51.97 mm, the own confidence 50.42 mm (without feedback 50.87 mm; 35 joint-frames better than
   without feedback by > 2 cm, 8 worse; halves 300–375 / 376–450 48.96 / 53.28 against 49.42 /
   53.70 mm, actor 1 52.87 against 53.41, actor 3 45.76 against 46.02); PCP 98.67 in all.
   `report_fused_conf` restores the fused score.
   A detected joint gets an isotropic covariance from its own (unfused) confidence (σ model of
   `candidate_fusion` with σ₁ = 7 px at OpenPose's 368 px net height: 7·776/368 ≈ 14.8 image px
   on Shelf), a joint taken from a feedback peak the feedback's covariance (the backend
   recognises such echoes and ignores them: server/fusion/echo.py); box = extent of the valid
   keypoints. A person assembled only from feedback peaks is
   reported as the feedback person with scaled confidences (`feedback_person_percept`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from api.joints import BODY25_TO_COCO17, N_COCO, J
from api.messages import Feedback, PersonPercept
from edge_client.perception.candidate_fusion import CandidateSigmaModel, fuse_candidates
from edge_client.perception.candidates import BottomUpCandidates
from edge_client.perception.feedback_fusion import (
    JOINT_CONF_THRESHOLD,
    FeedbackArrays,
    FeedbackSettings,
    agrees_with_feedback,
    cov_iso,
    feedback_arrays,
    feedback_density_at,
    feedback_person_percept,
    fresh_feedback,
    make_percepts,
    regularised_cov,
)
from edge_client.sources.base import SourceFrame

N_BODY25 = 25
BODY25_NECK, BODY25_MIDHIP = 1, 8
# BODY25 limbs (A→B) in OpenPose's PAF order, as in the Shelf detection files.
BODY25_LIMBS: tuple[tuple[int, int], ...] = (
    (1, 8), (9, 10), (10, 11), (8, 9), (8, 12), (12, 13), (13, 14), (1, 2), (2, 3), (3, 4), (2, 17),
    (1, 5), (5, 6), (6, 7), (5, 18), (1, 0), (0, 15), (0, 16), (15, 17), (16, 18), (14, 19),
    (19, 20), (14, 21), (11, 22), (22, 23), (11, 24),
)
REDUNDANT_LIMBS = frozenset({(2, 17), (5, 18)})  # ear–shoulder: confirm, never start a person
# OpenPose defaults: 368 px net height, training σ = 7 net px; Shelf images are 776 px high.
OPENPOSE_NET_PX_SHELF = 776.0 / 368.0  # image px per net (= upsampled heatmap) px
OPENPOSE_SIGMA1_NET_PX = 7.0
MIN_SUBSET_PARTS = 3
MIN_SUBSET_MEAN_SCORE = 0.4
MIN_AFFINITY = 0.05


@dataclass(frozen=True)
class BottomUpSettings:
    """feedback: fusion settings; heatmap_px: image px per heatmap px (floor/cap scale);
    sigma1_hm_px: σ of a c = 1 peak in heatmap px; fb_affinity: ρ of the affinity model;
    explain_threshold: overlap above which a detection explains a feedback peak;
    link_veto: feedback vetoes image links between two tracked persons' candidates (step 4);
    report_fused_conf: a detected joint reports its fused score instead of its own (step 6);
    min_affinity, min_parts, min_mean_score: OpenPose assembly thresholds."""

    feedback: FeedbackSettings = field(default_factory=FeedbackSettings)
    conf_threshold: float = JOINT_CONF_THRESHOLD
    heatmap_px: float = OPENPOSE_NET_PX_SHELF
    sigma1_hm_px: float = OPENPOSE_SIGMA1_NET_PX
    fb_affinity: float = 0.5
    explain_threshold: float = 0.5
    link_veto: bool = True
    report_fused_conf: bool = False
    min_affinity: float = MIN_AFFINITY
    min_parts: int = MIN_SUBSET_PARTS
    min_mean_score: float = MIN_SUBSET_MEAN_SCORE


def feedback_to_body25(fb: FeedbackArrays) -> tuple[NDArray[np.float64], ...]:
    """Feedback COCO-17 joints → BODY25 types.

    Returns uv (25, P, 2), cov (25, P, 3), conf (25, P), valid (25, P) (bool as float 0/1),
    occluded (25, P) (bool as float); types without a COCO counterpart are invalid.
    """
    P = fb.n
    uv = np.zeros((N_BODY25, P, 2))
    cov = np.tile(np.array([1.0, 0.0, 1.0]), (N_BODY25, P, 1))
    conf = np.zeros((N_BODY25, P))
    valid = np.zeros((N_BODY25, P), dtype=bool)
    occ = np.zeros((N_BODY25, P), dtype=bool)
    m = np.asarray(BODY25_TO_COCO17)
    uv[m] = np.swapaxes(fb.uv_px, 0, 1)
    cov[m] = np.swapaxes(fb.cov_px2, 0, 1)
    conf[m] = fb.conf.T
    valid[m] = fb.valid.T
    occ[m] = fb.occluded.T
    for t, (a, b) in ((BODY25_NECK, (J["l_shoulder"], J["r_shoulder"])),
                      (BODY25_MIDHIP, (J["l_hip"], J["r_hip"]))):
        uv[t] = 0.5 * (fb.uv_px[:, a] + fb.uv_px[:, b])
        cov[t] = 0.25 * (fb.cov_px2[:, a] + fb.cov_px2[:, b])
        conf[t] = np.minimum(fb.conf[:, a], fb.conf[:, b])
        valid[t] = fb.valid[:, a] & fb.valid[:, b]
        occ[t] = fb.occluded[:, a] | fb.occluded[:, b]
    uv = np.where(valid[..., None], uv, 0.0)
    cov = np.where(valid[..., None], cov, np.array([1.0, 0.0, 1.0]))
    return uv, cov, conf, valid, occ


@dataclass
class FusedFrame:
    """Candidates per BODY25 type after fusion (detections first, then added feedback peaks).

    uv[t]: (n_t, 2); score[t]: (n_t,) fused, unclipped; cov[t]: (n_t, 3); fb_person[t]: (n_t,)
    feedback person index of an added peak, −1 for a detection; member[t]: (n_t, P) memberships;
    affinity[l]: (n_a, n_b) for limb l; own[t]: (n_t,) a detection's own confidence, an added
    peak's score (what a percept reports by default, module docstring step 6).
    """

    uv: list[NDArray[np.float64]]
    score: list[NDArray[np.float64]]
    cov: list[NDArray[np.float64]]
    fb_person: list[NDArray[np.int64]]
    member: list[NDArray[np.float64]]
    affinity: list[NDArray[np.float64]]
    own: list[NDArray[np.float64]]


def fuse_frame(
    cands: BottomUpCandidates, fb: FeedbackArrays | None, settings: BottomUpSettings
) -> FusedFrame:
    """Apply feedback to a frame's candidates (steps 1–4 of the module docstring)."""
    T = len(cands.uv_px)
    fs = settings.feedback
    hm = settings.heatmap_px
    model = CandidateSigmaModel(sigma1_px=settings.sigma1_hm_px * hm, sigma_max_px=fs.sigma_cap_hm_px * hm)
    uv_d = [np.asarray(u, dtype=np.float64).reshape(-1, 2) for u in cands.uv_px]
    c_d = [np.asarray(c, dtype=np.float64).reshape(-1) for c in cands.conf]
    if fb is None or fb.n == 0:
        return FusedFrame(
            uv=uv_d, score=c_d, cov=[cov_iso(model.sigma(np.minimum(c, 1.0))) for c in c_d],
            fb_person=[np.full(len(c), -1, dtype=np.int64) for c in c_d],
            member=[np.zeros((len(c), 0)) for c in c_d],
            affinity=[np.asarray(a, dtype=np.float64) for a in cands.paf], own=c_d,
        )
    P = fb.n
    floor_px2, cap_px = fs.floor_hm_px2 * hm**2, fs.sigma_cap_hm_px * hm
    f_uv, f_cov, f_conf, f_valid, f_occ = feedback_to_body25(fb)
    if T > N_BODY25:
        raise ValueError(f"bottom-up candidates have {T} joint types; BODY25 expected")
    # Pad to (T, N, ...) so all joint types are fused in one vectorised call.
    N = max((len(c) for c in c_d), default=0)
    U = np.zeros((T, N, 2))
    C = np.zeros((T, N))
    for t in range(T):
        U[t, : len(c_d[t])] = uv_d[t]
        C[t, : len(c_d[t])] = c_d[t]
    S = model.sigma(C)
    fused = fuse_candidates(U, C, S, f_uv[:T], f_cov[:T], f_valid[:T], fs.alpha, fs.beta, floor_px2, cap_px)
    # Overlap of candidate bump and feedback Gaussian: cov_p + σ_n² I, cap widened accordingly.
    s2 = S**2
    cov_sum = f_cov[:T, None, :, :] + np.stack([s2, np.zeros_like(s2), s2], axis=-1)[:, :, None, :]
    E = feedback_density_at(U[:, :, None, :], f_uv[:T, None, :, :], cov_sum, floor_px2,
                            float(np.hypot(cap_px, model.sigma_max_px)))
    E = E * f_valid[:T, None, :] * (C > 0)[:, :, None]  # (T, N, P)
    explained = E.max(axis=1) >= settings.explain_threshold if N else np.zeros((T, P), dtype=bool)
    # Covariances for every (type, candidate) at once; the loop below only picks rows. A detection
    # keeps the spread of its own confidence (feedback re-scores it, it does not move it); an added
    # feedback peak carries the feedback's covariance (as in topdown.py).
    R = regularised_cov(f_cov[:T], floor_px2, cap_px)  # (T, P, 2, 2)
    cov_fb_all = np.stack([R[..., 0, 0], R[..., 0, 1], R[..., 1, 1]], axis=-1)  # (T, P, 3)
    occ = f_occ[:T] & f_valid[:T] if fs.occlusion else np.zeros((T, P), dtype=bool)
    # With a gate, a flagged joint that some detection of its type (≥ the part threshold) agrees
    # with under both covariances (as topdown.py) is fused as if unflagged.
    agree = agrees_with_feedback(U[:, :, None, :], cov_iso(S)[:, :, None, :], f_uv[:T, None, :, :],
                                 cov_fb_all[:, None, :, :], fs.occlusion_gate_chi2)  # (T, N, P)
    agree = agree & (C >= settings.conf_threshold)[:, :, None]
    occ = occ & ~agree.any(axis=1)
    # The other flagged joints drop the detections they explain and take the feedback.
    drop = np.any((E >= settings.explain_threshold) & occ[:, None, :], axis=2)  # (T, N)
    add = f_valid[:T] & (~explained | occ)  # (T, P)
    sc_fb_all = np.where(occ, f_conf[:T], fused.fb_score)  # (T, P)
    cov_det_all = cov_iso(S)  # (T, N, 3)
    # Each type's candidates out: its kept detections, then its added feedback peaks, in order.
    # Built over (T, N + P) slots at once and split per type (a loop over types and limbs cost
    # more than all the maths above on Shelf).
    n_det = np.array([len(c) for c in c_d])
    slot = np.concatenate([(np.arange(N)[None, :] < n_det[:, None]) & ~drop, add], axis=1)  # (T, N+P)
    bounds = np.concatenate([[0], np.cumsum(slot.sum(axis=1))]).tolist()

    def per_type(detections: NDArray[Any], peaks: NDArray[Any]) -> list[NDArray[Any]]:
        rows = np.concatenate([detections, peaks], axis=1)[slot]
        return [rows[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]

    fb_eye = np.broadcast_to(np.eye(P), (T, P, P))
    member_slots = np.concatenate([E, fb_eye], axis=1)  # (T, N+P, P)
    uv_out = per_type(U, f_uv[:T])
    sc_out = per_type(fused.score, sc_fb_all)
    cov_out = per_type(cov_det_all, cov_fb_all)
    fbp_out = per_type(np.full((T, N), -1, dtype=np.int64), np.broadcast_to(np.arange(P), (T, P)))
    mem_out = per_type(E, fb_eye)
    own_out = per_type(C, sc_fb_all)
    # Limb affinities in slot space for all limbs at once: the image's PAF between detections
    # (none to an added peak), vetoed across two tracked persons, raised to the same-person evidence.
    L = len(cands.limbs)
    limb_a = np.array([ab[0] for ab in cands.limbs], dtype=np.int64).reshape(L)
    limb_b = np.array([ab[1] for ab in cands.limbs], dtype=np.int64).reshape(L)
    A = np.zeros((L, N + P, N + P))
    for l, (ta, tb) in enumerate(cands.limbs):
        A[l, : n_det[ta], : n_det[tb]] = np.asarray(cands.paf[l], dtype=np.float64).reshape(n_det[ta], n_det[tb])
    m_a, m_b = member_slots[limb_a], member_slots[limb_b]  # (L, N+P, P)
    # How surely one feedback person explains both ends.
    # (L, N+P, N+P), a limb at a time: all limbs at once hold L·(N+P)²·P products (218 MB at 64 persons).
    same = np.stack([(m_a[l][:, None, :] * m_b[l][None, :, :]).max(axis=-1, initial=0.0) for l in range(L)]) \
        if L else np.zeros((0, N + P, N + P))
    if settings.link_veto:
        A = A * (1.0 - cross_person_evidence(m_a, m_b))
    aff_slots = np.maximum(A, settings.fb_affinity * same)
    kept = [np.flatnonzero(row) for row in slot]
    aff_out = [aff_slots[l][kept[ta][:, None], kept[tb][None, :]] for l, (ta, tb) in enumerate(cands.limbs)]
    return FusedFrame(uv_out, sc_out, cov_out, fbp_out, mem_out, aff_out, own_out)


def _top_two(m: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Largest value, its index and the second largest (0 with one entry) over the last axis."""
    best = np.argmax(m, axis=-1)
    first = np.take_along_axis(m, best[..., None], axis=-1)[..., 0]
    if m.shape[-1] < 2:
        return first, best, np.zeros_like(first)
    rest = m.copy()
    np.put_along_axis(rest, best[..., None], -np.inf, axis=-1)
    return first, best, rest.max(axis=-1)


def cross_person_evidence(m_a: NDArray[np.float64], m_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """max over persons p ≠ q of m_a[..., i, p] · m_b[..., j, q]: how surely two *different*
    feedback persons explain the two ends of a link. m_a (..., I, P), m_b (..., J, P), entries ≥ 0
    → (..., I, J); 0 with fewer than two persons.

    From each side's top two: the two best persons differ → a₁·b₁; they coincide → max(a₁·b₂,
    a₂·b₁) (any other pair is no larger). The same products as the (I, J, P, P) outer product,
    whose memory grows as P⁴·I² (555 MB for a 24-person frame).
    """
    if m_a.shape[-1] < 2 or m_a.shape[-2] == 0 or m_b.shape[-2] == 0:
        return np.zeros((*m_a.shape[:-1], m_b.shape[-2]))
    a1, ia, a2 = _top_two(m_a)
    b1, ib, b2 = _top_two(m_b)
    a1, ia, a2 = a1[..., :, None], ia[..., :, None], a2[..., :, None]
    b1, ib, b2 = b1[..., None, :], ib[..., None, :], b2[..., None, :]
    return np.where(ia != ib, a1 * b1, np.maximum(a1 * b2, a2 * b1))


def assemble_persons(
    score: list[NDArray[np.float64]],
    affinity: list[NDArray[np.float64]],
    limbs: tuple[tuple[int, int], ...],
    n_types: int = N_BODY25,
    min_affinity: float = MIN_AFFINITY,
    min_parts: int = MIN_SUBSET_PARTS,
    min_mean_score: float = MIN_SUBSET_MEAN_SCORE,
) -> NDArray[np.int64]:
    """Greedy OpenPose assembly. score[t]: (n_t,); affinity[l]: (n_a, n_b) for limbs[l] = (a, b).

    Returns (persons, n_types) candidate indices per joint type, −1 where absent; persons ordered
    by their total score, highest first.
    """
    parts: list[NDArray[np.int64]] = []
    tot: list[float] = []
    cnt: list[int] = []
    for l, (a, b) in enumerate(limbs):
        A = affinity[l]
        if A.size == 0:
            continue
        ii, jj = np.nonzero(A > min_affinity)
        order = np.argsort(-A[ii, jj], kind="stable")
        used_a: set[int] = set()
        used_b: set[int] = set()
        for i, j in zip(ii[order].tolist(), jj[order].tolist(), strict=True):
            if i in used_a or j in used_b:
                continue
            used_a.add(i)
            used_b.add(j)
            s = float(A[i, j])
            found = [k for k, p in enumerate(parts) if p[a] == i or p[b] == j]
            if len(found) == 1:
                k = found[0]
                for t, c in ((a, i), (b, j)):
                    if parts[k][t] == -1:
                        parts[k][t] = c
                        cnt[k] += 1
                        tot[k] += float(score[t][c]) + s
            elif len(found) == 2:
                k1, k2 = found
                if not np.any((parts[k1] >= 0) & (parts[k2] >= 0)):
                    parts[k1] = np.where(parts[k1] >= 0, parts[k1], parts[k2])
                    cnt[k1] += cnt[k2]
                    tot[k1] += tot[k2] + s
                    del parts[k2], cnt[k2], tot[k2]
            elif (a, b) not in REDUNDANT_LIMBS:
                p = np.full(n_types, -1, dtype=np.int64)
                p[a], p[b] = i, j
                parts.append(p)
                cnt.append(2)
                tot.append(float(score[a][i]) + float(score[b][j]) + s)
    keep = [k for k in range(len(parts)) if cnt[k] >= min_parts and tot[k] / cnt[k] >= min_mean_score]
    keep.sort(key=lambda k: -tot[k])
    if not keep:
        return np.zeros((0, n_types), dtype=np.int64)
    return np.stack([parts[k] for k in keep])


class BottomUpPerception:
    """Perception for SourceFrame.payload = BottomUpCandidates in BODY25 (Shelf replay)."""

    def __init__(self, settings: BottomUpSettings | FeedbackSettings | None = None) -> None:
        # A bare FeedbackSettings (what the daemon's settings decide) keeps the other defaults.
        if isinstance(settings, FeedbackSettings):
            settings = BottomUpSettings(feedback=settings)
        self.settings = settings or BottomUpSettings()

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]:
        cands: BottomUpCandidates = frame.payload
        st = self.settings
        persons = fresh_feedback(feedback, frame.capture_time_s, st.feedback)
        fb = feedback_arrays(persons) if persons else None
        ff = fuse_frame(cands, fb, st)
        T = len(cands.uv_px)
        subsets = assemble_persons(ff.score, ff.affinity, cands.limbs, T, st.min_affinity,
                                   st.min_parts, st.min_mean_score)
        m = np.asarray(BODY25_TO_COCO17)
        reported = ff.score if st.report_fused_conf else ff.own
        # Assembled persons are built together at the end (one check over all of them); a person
        # made only of feedback peaks is the feedback person itself, at its place in the order.
        out: list[PersonPercept | None] = []
        rows: list[tuple[NDArray[np.float64], float, NDArray[np.float64], NDArray[np.float64],
                         NDArray[np.float64]]] = []
        for sub in subsets:
            idx = sub[m]  # (17,) candidate index per COCO joint
            has = idx >= 0
            all_parts = [ff.fb_person[t][i] for t, i in enumerate(sub) if i >= 0]
            if fb is not None and all(p >= 0 for p in all_parts) and len(set(all_parts)) == 1:
                if st.feedback.add_unmatched:
                    pp = feedback_person_percept(fb, int(all_parts[0]), st.feedback, st.conf_threshold)
                    if pp is not None:
                        out.append(pp)
                continue
            uv = np.zeros((N_COCO, 2))
            sc = np.zeros(N_COCO)
            cov = cov_iso(np.full(N_COCO, st.feedback.sigma_cap_hm_px * st.heatmap_px))
            for i in np.flatnonzero(has):
                t, c = m[i], idx[i]
                uv[i], sc[i], cov[i] = ff.uv[t][c], reported[t][c], ff.cov[t][c]
            ok = sc >= st.conf_threshold
            conf = np.where(ok, np.minimum(sc, 1.0), 0.0)
            if not np.any(ok):
                continue
            box = np.concatenate([uv[ok].min(axis=0), uv[ok].max(axis=0)])
            mean_score = float(np.mean([ff.score[t][i] for t, i in enumerate(sub) if i >= 0]))
            rows.append((box, mean_score, uv, conf, cov))
            out.append(None)
        if not rows:
            return [pp for pp in out if pp is not None]
        boxes, scores, uvs, confs, covs = zip(*rows, strict=True)
        built = iter(make_percepts(np.stack(boxes), scores, np.stack(uvs), np.stack(confs), np.stack(covs)))
        return [next(built) if pp is None else pp for pp in out]
