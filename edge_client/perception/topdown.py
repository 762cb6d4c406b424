"""Top-down perception: person boxes with K candidates per COCO joint → PersonPercepts.

Per detected person: match feedback persons by box IoU (Hungarian, min IoU), re-score the
candidates with the fusion formula, add the feedback peak as a candidate for joints the detector
has no candidate ≥ 0.30 for, take the best per joint. A detected joint reports its own (unfused)
confidence, thresholded at 0.30, and an isotropic covariance from it (`candidate_fusion` documents
both models); a recovered one the fused score and the feedback's covariance. Joints flagged
occluded take the feedback (with the optional gate `FeedbackSettings.occlusion_gate_chi2`: unless
the detector's own top candidate agrees with it); unmatched feedback persons are added. Without
usable feedback the result is exactly the plain top-1 candidate. Recovered joints are the
backend's own prediction: the backend recognises and ignores them (server/fusion/echo.py), they
serve the sensor's own interpretation.

Pixel scales: candidates are in image pixels, the feedback constants in heatmap pixels. A top-down
keypoint net sees the box enlarged 1.25× in a 192×256 crop and outputs 48×64 heatmaps, so one
heatmap pixel is max(1.25·box_w/48, 1.25·box_h/64) image pixels (reference parameters, "crop /
model input").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from api.covariance import to_wire as cov_wire
from api.joints import N_COCO
from api.messages import Feedback, PersonPercept
from edge_client.perception.candidate_fusion import CandidateSigmaModel, fuse_candidates
from edge_client.perception.candidates import TopDownCandidates
from edge_client.perception.feedback_fusion import (
    JOINT_CONF_THRESHOLD,
    FeedbackArrays,
    FeedbackSettings,
    agrees_with_feedback,
    cov_iso,
    feedback_arrays,
    feedback_person_percept,
    fresh_feedback,
    make_percept,
    make_percepts,
    match_feedback,
    regularised_cov,
)
from edge_client.sources.base import SourceFrame

HEATMAP_W, HEATMAP_H = 48, 64  # 192×256 crop at stride 4
CROP_SCALE = 1.25
SIGMA1_HM_PX = 2.0  # training-target σ of top-down heatmap regressors (SimpleBaseline/HRNet)


# Feedback density (peak 1) at a detected candidate above which that candidate explains the peak
# (the same rule as bottomup.BottomUpSettings.explain_threshold).
EXPLAIN_DENSITY = 0.5


@dataclass(frozen=True)
class TopDownSettings:
    """feedback: fusion settings; conf_threshold: part threshold (0.30); sigma1_hm_px: σ of a c = 1
    peak in heatmap px; crop_scale: box enlargement of the keypoint crop."""

    feedback: FeedbackSettings = field(default_factory=FeedbackSettings)
    conf_threshold: float = JOINT_CONF_THRESHOLD
    sigma1_hm_px: float = SIGMA1_HM_PX
    crop_scale: float = CROP_SCALE


def heatmap_px(box_px: ArrayLike, crop_scale: float = CROP_SCALE) -> NDArray[np.float64]:
    """Image pixels per heatmap pixel for person boxes (..., 4) x0, y0, x1, y1 → (...)."""
    box = np.asarray(box_px, dtype=np.float64)
    w = np.maximum(box[..., 2] - box[..., 0], 1.0)
    h = np.maximum(box[..., 3] - box[..., 1], 1.0)
    return crop_scale * np.maximum(w / HEATMAP_W, h / HEATMAP_H)


def _sigma_model(box_px: ArrayLike, settings: TopDownSettings) -> CandidateSigmaModel:
    """The candidates' σ(c) in image px for person boxes (..., 4): scales (..., 1) per person."""
    hm = heatmap_px(box_px, settings.crop_scale)[..., None]
    return CandidateSigmaModel(sigma1_px=settings.sigma1_hm_px * hm,  # type: ignore[arg-type]
                               sigma_max_px=settings.feedback.sigma_cap_hm_px * hm)


def _thresholded(
    uv_px: NDArray[np.float64], score: NDArray[np.float64], cov_px2: NDArray[np.float64],
    model: CandidateSigmaModel, settings: TopDownSettings,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Joints (..., 17) scoring below the part threshold get confidence 0 and the σ cap."""
    ok = score >= settings.conf_threshold
    confidence = np.where(ok, np.minimum(score, 1.0), 0.0)
    cap = cov_iso(np.broadcast_to(model.sigma_max_px, score.shape))
    return uv_px, confidence, np.where(ok[..., None], cov_px2, cap)


def plain_joints(
    box_px: NDArray[np.float64], uv_px: NDArray[np.float64], conf: NDArray[np.float64],
    settings: TopDownSettings,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Keypoints of N persons without feedback: each joint's top candidate, thresholded, with the
    covariance of its confidence. box_px (N, 4), uv_px (N, 17, K, 2), conf (N, 17, K) →
    uv_px (N, 17, 2), confidence (N, 17) in [0, 1] (0 = below threshold), cov_px2 (N, 17, 3)."""
    model = _sigma_model(box_px, settings)
    n, k = conf.shape[0], conf.shape[-1]
    if k == 0:
        score, uv_best = np.zeros((n, N_COCO)), np.zeros((n, N_COCO, 2))
    else:
        best = np.argmax(conf, axis=-1)[..., None]  # (N, 17, 1)
        score = np.take_along_axis(conf, best, axis=-1)[..., 0]
        uv_best = np.take_along_axis(uv_px, best[..., None], axis=-2)[..., 0, :]
    return _thresholded(uv_best, score, cov_iso(model.sigma(score)), model, settings)


def fused_joints(
    det: TopDownCandidates,
    fb: FeedbackArrays,
    p: int,
    settings: TopDownSettings,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One person's keypoints from its candidates and its matched feedback person p.

    Returns uv_px (17, 2), confidence (17,) in [0, 1] (0 = below threshold), cov_px2 (17, 3).
    """
    fs = settings.feedback
    hm = float(heatmap_px(det.box_px, settings.crop_scale))
    model = _sigma_model(det.box_px, settings)
    K = int(np.size(det.conf)) // N_COCO  # explicit: numpy cannot infer a -1 axis of a size-0 array
    uv = np.asarray(det.uv_px, dtype=np.float64).reshape(N_COCO, K, 2)
    conf = np.asarray(det.conf, dtype=np.float64).reshape(N_COCO, K)
    j = np.arange(N_COCO)
    floor_px2, cap_px = fs.floor_hm_px2 * hm**2, fs.sigma_cap_hm_px * hm
    fused = fuse_candidates(
        uv, conf, model.sigma(conf), fb.uv_px[p][:, None, :], fb.cov_px2[p][:, None, :],
        fb.valid[p][:, None], fs.alpha, fs.beta, floor_px2, cap_px,
    )
    # A feedback peak that a detected candidate already explains is that candidate (as NMS on a
    # fused heatmap would merge them): the detection keeps its own location, boosted. Without
    # this the prediction replaces every nearby detection and the loop only echoes itself.
    explained = fused.density.max(axis=1) >= EXPLAIN_DENSITY if K else np.zeros((N_COCO, 1), bool)
    # The peak only recovers a joint the detector has no usable candidate for. Unexplained, it
    # scores s·α (1.5 with the paper's gains) and would beat every detection that disagrees
    # with the prediction. Measured on `bench sim` (16 cameras, 6 persons, 100 frames, the
    # server ignoring echoed joints): MPJPE 45 → 62 → 70 mm over the run with it, 35 mm flat
    # as without feedback with this rule.
    detected = (conf >= settings.conf_threshold).any(axis=1) if K else np.zeros(N_COCO, bool)
    fb_score = np.where(explained | detected[:, None], 0.0, fused.fb_score)
    scores = np.concatenate([fused.score, fb_score], axis=1)  # (17, K+1)
    uvs = np.concatenate([uv, fb.uv_px[p][:, None, :]], axis=1)
    best = np.argmax(scores, axis=1)
    score = scores[j, best]
    uv_best = uvs[j, best]
    # Covariance says where the point came from: a detection keeps the spread of its own
    # (unfused) confidence — feedback re-scored it but did not move it; a recovered joint
    # carries the prediction's projected covariance, not that of a confident detection.
    from_fb = best == K
    c_own = np.concatenate([conf, np.zeros((N_COCO, 1))], axis=1)[j, best]
    fb_cov = cov_wire(regularised_cov(fb.cov_px2[p], floor_px2, cap_px))
    cov = np.where(from_fb[:, None], fb_cov, cov_iso(model.sigma(c_own)))
    # And a detection reports its own confidence: the fused score holds the backend's prediction,
    # which the backend would then count twice, and lifts weak (occluded, 3× noisier) joints to
    # full triangulation weight. The fused score only chose the candidate. Measured on `bench sim`
    # (16 cameras, 6 persons, 300 frames): MPJPE 35.64 mm reporting the fused score, 34.42 mm
    # reporting own confidences, 34.73 mm without feedback (2D error 3.93 → 3.80 px).
    score = np.where(from_fb, score, c_own)
    if fs.occlusion:
        # A flagged joint drops the detector's own top candidate and takes the feedback; with
        # a gate (off by default, FeedbackSettings documents why) only when the two disagree,
        # a detection agreeing under both covariances keeping the normal fusion.
        top = np.argmax(conf, axis=1) if K else np.zeros(N_COCO, dtype=np.int64)
        c_top = conf[j, top] if K else np.zeros(N_COCO)
        uv_top = uv[j, top] if K else np.zeros((N_COCO, 2))
        agree = (c_top >= settings.conf_threshold) & agrees_with_feedback(
            uv_top, cov_iso(model.sigma(c_top)), fb.uv_px[p], fb_cov, fs.occlusion_gate_chi2)
        occ = fb.occluded[p] & fb.valid[p] & ~agree
        uv_best = np.where(occ[:, None], fb.uv_px[p], uv_best)
        score = np.where(occ, fb.conf[p], score)
        cov = np.where(occ[:, None], fb_cov, cov)
    return _thresholded(uv_best, score, cov, model, settings)


def _plain_percepts(dets: Sequence[TopDownCandidates], settings: TopDownSettings) -> list[PersonPercept]:
    """`plain_joints` over persons in batches of one candidate count K (a detector may vary it)."""
    out: list[PersonPercept | None] = [None] * len(dets)
    by_k: dict[int, list[int]] = {}
    for i, det in enumerate(dets):
        by_k.setdefault(int(np.size(det.conf)) // N_COCO, []).append(i)
    for k, rows in by_k.items():
        n = len(rows)  # explicit sizes: numpy cannot infer a -1 axis of a size-0 array (k = 0)
        box = np.array([dets[i].box_px for i in rows], dtype=np.float64).reshape(n, 4)
        uv = np.array([dets[i].uv_px for i in rows], dtype=np.float64).reshape(n, N_COCO, k, 2)
        conf = np.array([dets[i].conf for i in rows], dtype=np.float64).reshape(n, N_COCO, k)
        uv_best, confidence, cov = plain_joints(box, uv, conf, settings)
        scores = [dets[i].score for i in rows]
        for i, person in zip(rows, make_percepts(box, scores, uv_best, confidence, cov), strict=True):
            out[i] = person
    return [p for p in out if p is not None]


class TopDownPerception:
    """Perception for SourceFrame.payload = list[TopDownCandidates] (the simulated sensor)."""

    def __init__(self, settings: TopDownSettings | FeedbackSettings | None = None) -> None:
        # A bare FeedbackSettings (what the daemon's settings decide) keeps the other defaults.
        if isinstance(settings, FeedbackSettings):
            settings = TopDownSettings(feedback=settings)
        self.settings = settings or TopDownSettings()

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]:
        dets: Sequence[TopDownCandidates] = frame.payload or []
        fs = self.settings.feedback
        persons = fresh_feedback(feedback, frame.capture_time_s, fs)
        fb = feedback_arrays(persons) if persons else None
        match: dict[int, int] = {}
        if fb is not None and dets:
            boxes = np.array([d.box_px for d in dets], dtype=np.float64)
            match = {int(i): int(p) for i, p in match_feedback(boxes, fb.box_px, fs.min_iou)}
        # Persons without matched feedback in one batch; the matched ones fused one by one.
        plain = iter(_plain_percepts([d for i, d in enumerate(dets) if i not in match], self.settings))
        out: list[PersonPercept] = []
        for i, det in enumerate(dets):
            if fb is None or i not in match:
                out.append(next(plain))
                continue
            uv, conf, cov = fused_joints(det, fb, match[i], self.settings)
            out.append(make_percept(det.box_px, det.score, uv, conf, cov))
        if fb is not None and fs.add_unmatched:
            matched = set(match.values())
            for p in range(fb.n):
                if p not in matched:
                    pp = feedback_person_percept(fb, p, fs, self.settings.conf_threshold)
                    if pp is not None:
                        out.append(pp)
        return out
