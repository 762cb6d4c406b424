"""Semantic feedback fusion, shared by every perception path (candidates now, real heatmaps later).

The backend sends each sensor its fused skeletons projected into that sensor's view
(`api.messages.Feedback`): per person a box, 17 COCO joints with 2×2 covariances, confidences and
occlusion flags. A sensor fuses them with its own detection heatmaps (mission §1):

    H = s·((1−α−β)·H_det + α·H_fb + β·H_fb⊙H_det),   s = 1/(1−α−β),   α, β ≥ 0, α+β < 1.

Without feedback (H_fb = 0) the detection is returned unchanged; any positive feedback raises
the value (∂H/∂H_fb = s·(α + β·H_det) > 0). Note the fused value is not bounded by 1: at the feedback
peak (H_fb = 1) it is s·(α + (1−α)·H_det) ≥ s·α (1.5 with the paper's gains), so a confidence sent
over the wire is clipped to [0, 1] while the unclipped value is kept for ranking candidates.

The feedback heatmap of a joint is a Gaussian of peak 1 with the projected covariance plus a floor
on the diagonal, its standard deviation capped, drawn to 3σ (Mahalanobis distance ≤ 3) — the
reference parameters' "feedback Gaussian" row (1.5 px² floor, σ ≤ 10 heatmap px). Floor and cap are
in *heatmap* pixels; a caller working in image pixels scales them by its heatmap pixel size.

Feedback persons are matched to local detections by box IoU with the Hungarian method (min IoU
0.40); feedback whose capture time is more than 1.0 s away from the frame's is ignored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from api.covariance import from_wire as cov_matrix
from api.joints import N_COCO
from api.messages import Feedback, FeedbackPerson, PersonPercept

# Reference parameters, "Edge sensor" table.
ALPHA_PAPER, BETA_PAPER = 0.15, 0.75  # found by hyper-parameter search (paper)
ALPHA_REFCODE, BETA_REFCODE = 0.056, 0.876  # public reference code
# Reference: 1.0 s. Measured shorter: on Shelf, feedback older than ~0.5 s is worse than none
# (FeedbackSettings.max_age_s).
FEEDBACK_MAX_AGE_S = 0.5
FEEDBACK_MIN_IOU = 0.40
FEEDBACK_FLOOR_HM_PX2 = 1.5  # added to the projected covariance's diagonal, heatmap px²
FEEDBACK_SIGMA_CAP_HM_PX = 10.0  # σ capped at 10 heatmap px
FEEDBACK_TRUNCATE_SIGMA = 3.0  # drawn to 3σ
JOINT_CONF_THRESHOLD = 0.30  # part confidence threshold
CHI2_2D_99 = 9.21  # χ²₂ 99 % quantile: gate of a detection agreeing with an occluded joint's feedback


@dataclass(frozen=True)
class FeedbackSettings:
    """How a sensor uses feedback.

    alpha, beta: fusion gains. Default: the paper's 0.15 / 0.75 (the reference code used
        0.056 / 0.876). Measured, no difference: Shelf 300–450 (offline loop, feedback of the
        previous frameset) PCP 98.67 with both; `bench sim` 16 cameras / 6 persons / 150 frames
        MPJPE 33.5 mm and 2D error 3.74 px with both. Once feedback peaks only recover undetected
        joints (topdown.py), the gains only rank candidates near a prediction, and both rank alike;
        with the bottom-up percepts reporting the detections' own confidences, Shelf 300–450's
        outputs are identical with both (mean 3D joint error 50.42 mm, `pcp.joint_error_mm`).
    max_age_s: feedback whose capture time differs from the frame's by more is ignored. Reference
        1.0 s; 0.5 s because stale feedback hurts: Shelf 300–450 offline (bottom-up veto and own
        confidences), feedback predicted one frame ahead but used k frames later (its capture time
        (k−1)·40 ms from the frame's): mean 3D joint error 50.58 / 50.71 / 50.70 / 50.79 / 50.95 /
        51.28 mm at 40 / 120 / 280 / 400 / 600 / 960 ms, against 50.87 mm without feedback and
        50.42 mm fresh (with the earlier boosted links and fused confidences it broke even near
        0.2 s). Predicted the whole way ahead instead: 50.51 mm at 120 ms, 50.83 at 240, 51.33 at
        480. Live feedback arrives within 30 ms (p95) and `bench sim` uses it one frame (33 ms)
        old, so only a lagging link meets the limit (edge_client/settings.py has 0.5 s too).
    min_iou: box IoU below which a feedback person does not match a detection.
    floor_hm_px2, sigma_cap_hm_px: feedback Gaussian floor (heatmap px²) and σ cap (heatmap px).
    occlusion: joints flagged occluded drop the local detection and take the feedback (unless
        the gate below says they agree).
    occlusion_gate_chi2: a flagged joint's detection agrees with the feedback when its squared
        Mahalanobis distance under (feedback covariance + detection covariance) is below this; an
        agreeing detection is fused as if the joint were not flagged, so a false flag on a visible
        joint costs nothing. Default 0: every flagged joint takes the feedback (the issue's rule).
        Measured (`bench map`, hallucinating detector, seeds 0/1/2, one map): overall 2D error
        5.629 / 5.234 / 5.878 px with 0 (5.891 / 5.253 / 6.105 without flags), 5.803 / 5.253 / 6.221
        with χ²₂ 99 % (9.21); gating with the feedback covariance alone: 5.714 / 5.234 / 6.122. The candidate σ
        model (σ₁/c, wide at the hallucinations' 0.30–0.60) lets nearly every hallucination agree
        (behind furniture and detected: 13–15 px, as without flags), and the visible joints gain
        nothing (4.738 vs 4.740 px on seed 0): the flags' precision is 0.97–0.98. Applied by the
        candidate paths (topdown.py, bottomup.py); `fuse_person_heatmaps` (real heatmaps) does not
        gate: there every flagged joint takes the feedback.
    add_unmatched: feedback persons with no local detection are added as percepts.
    added_conf_scale: confidence multiplier for those added persons' joints (0.5: a joint the
        backend is fully sure of arrives at 0.5, and only feedback joints ≥ 0.6 survive the 0.30
        threshold — the server must not mistake its own prediction for a strong new measurement).
    enabled: master switch (False = perception ignores feedback completely).
    """

    alpha: float = ALPHA_PAPER
    beta: float = BETA_PAPER
    max_age_s: float = FEEDBACK_MAX_AGE_S
    min_iou: float = FEEDBACK_MIN_IOU
    floor_hm_px2: float = FEEDBACK_FLOOR_HM_PX2
    sigma_cap_hm_px: float = FEEDBACK_SIGMA_CAP_HM_PX
    occlusion: bool = True
    occlusion_gate_chi2: float = 0.0
    add_unmatched: bool = True
    added_conf_scale: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        check_gains(self.alpha, self.beta)
        if self.max_age_s < 0 or not 0 <= self.min_iou <= 1:
            raise ValueError("max_age_s must be ≥ 0 and min_iou in [0, 1]")
        if not self.occlusion_gate_chi2 >= 0:
            raise ValueError("occlusion_gate_chi2 must be ≥ 0 (0: flags always win)")
        if self.floor_hm_px2 < 0 or self.sigma_cap_hm_px <= 0 or not 0 <= self.added_conf_scale <= 1:
            raise ValueError("floor ≥ 0, sigma cap > 0 and added_conf_scale in [0, 1] required")


def check_gains(alpha: float, beta: float) -> float:
    """Validate α, β (≥ 0, α+β < 1) and return the normalisation s = 1/(1−α−β)."""
    if alpha < 0 or beta < 0 or alpha + beta >= 1:
        raise ValueError(f"fusion gains need alpha, beta ≥ 0 and alpha + beta < 1 (got {alpha}, {beta})")
    return 1.0 / (1.0 - alpha - beta)


def fuse_heatmaps(H_det: ArrayLike, H_fb: ArrayLike, alpha: float, beta: float) -> NDArray[np.float64]:
    """H = s·((1−α−β)·H_det + α·H_fb + β·H_fb⊙H_det), s = 1/(1−α−β).

    H_det, H_fb: broadcastable arrays, e.g. (..., J, h, w) heatmaps or (..., K) candidate scores.
    Returns the broadcast shape; identity when H_fb = 0 or α = β = 0.
    """
    s = check_gains(alpha, beta)
    d = np.asarray(H_det, dtype=np.float64)
    f = np.asarray(H_fb, dtype=np.float64)
    return s * ((1.0 - alpha - beta) * d + alpha * f + beta * f * d)


def fuse_person_heatmaps(
    H_det: NDArray[np.float64],
    H_fb: NDArray[np.float64],
    fb_conf: NDArray[np.float64],
    occluded: NDArray[np.bool_],
    settings: FeedbackSettings,
) -> NDArray[np.float64]:
    """Fuse one person's heatmaps; occluded joints take the feedback alone.

    H_det, H_fb: shape (J, h, w); fb_conf: (J,) feedback confidence; occluded: (J,) bool.
    An occluded joint's heatmap becomes H_fb·fb_conf (its peak is the backend's confidence).
    """
    H = fuse_heatmaps(H_det, H_fb, settings.alpha, settings.beta)
    if settings.occlusion:
        occ = np.asarray(occluded, dtype=bool) & (np.asarray(fb_conf) > 0)
        H = np.where(occ[:, None, None], H_fb * np.asarray(fb_conf)[:, None, None], H)
    return H


def agrees_with_feedback(
    uv_det_px: ArrayLike,
    cov_det_px2: ArrayLike,
    uv_fb_px: ArrayLike,
    cov_fb_px2: ArrayLike,
    gate_chi2: float = CHI2_2D_99,
) -> NDArray[np.bool_]:
    """Whether detections agree with the feedback: dᵀ(Σ_fb + Σ_det)⁻¹d < gate_chi2, d = u_det − u_fb.

    uv_det_px, uv_fb_px: (..., 2); cov_det_px2, cov_fb_px2: (..., 3) as (xx, xy, yy), same pixels,
    broadcastable. Non-finite inputs or a singular sum give False; gate 0 gives False. Returns (...) bool.
    """
    d = np.asarray(uv_det_px, dtype=np.float64) - np.asarray(uv_fb_px, dtype=np.float64)
    c = np.asarray(cov_det_px2, dtype=np.float64) + np.asarray(cov_fb_px2, dtype=np.float64)
    sxx, sxy, syy = c[..., 0], c[..., 1], c[..., 2]
    det = sxx * syy - sxy**2
    with np.errstate(invalid="ignore", divide="ignore"):
        m2 = (syy * d[..., 0] ** 2 - 2 * sxy * d[..., 0] * d[..., 1] + sxx * d[..., 1] ** 2) / det
    return np.isfinite(m2) & (det > 0) & (m2 < gate_chi2)


def _clipped_eigen(
    cov_px2: ArrayLike, floor_px2: float, sigma_cap_px: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Closed-form spectrum of the floored 2×2 covariances (..., 3): eigenvalues clipped to
    [1e-6, σ_cap²], μ_lo and μ_hi (...), and the projector onto the larger one's axis as
    (xx, xy, yy) (..., 3), zero where both eigenvalues are equal. Σ = μ_lo·I + (μ_hi − μ_lo)·P.
    (np.linalg.eigh over thousands of 2×2 matrices a frame cost more than the fusion around it.)"""
    c = np.asarray(cov_px2, dtype=np.float64)
    xx, xy, yy = c[..., 0] + floor_px2, c[..., 1], c[..., 2] + floor_px2
    mean = 0.5 * (xx + yy)
    half_gap = np.hypot(0.5 * (xx - yy), xy)  # (λ_hi − λ_lo) / 2
    lam_lo = mean - half_gap
    distinct = half_gap > 1e-12 * np.maximum(np.abs(mean), 1.0)
    inv_gap = np.where(distinct, 0.5 / np.where(distinct, half_gap, 1.0), 0.0)
    proj = np.stack([(xx - lam_lo) * inv_gap, xy * inv_gap, (yy - lam_lo) * inv_gap], axis=-1)
    mu_lo = np.clip(lam_lo, 1e-6, sigma_cap_px**2)
    mu_hi = np.clip(mean + half_gap, 1e-6, sigma_cap_px**2)
    return mu_lo, mu_hi, proj


def regularised_cov_wire(cov_px2: ArrayLike, floor_px2: float, sigma_cap_px: float) -> NDArray[np.float64]:
    """`regularised_cov` as (xx, xy, yy) (..., 3)."""
    mu_lo, mu_hi, proj = _clipped_eigen(cov_px2, floor_px2, sigma_cap_px)
    eye = np.array([1.0, 0.0, 1.0])
    return mu_lo[..., None] * eye + (mu_hi - mu_lo)[..., None] * proj


def regularised_precision_wire(cov_px2: ArrayLike, floor_px2: float, sigma_cap_px: float) -> NDArray[np.float64]:
    """The inverse of `regularised_cov` as (xx, xy, yy) (..., 3): 1/μ_lo·I + (1/μ_hi − 1/μ_lo)·P."""
    mu_lo, mu_hi, proj = _clipped_eigen(cov_px2, floor_px2, sigma_cap_px)
    eye = np.array([1.0, 0.0, 1.0])
    return (1.0 / mu_lo)[..., None] * eye + (1.0 / mu_hi - 1.0 / mu_lo)[..., None] * proj


def regularised_cov(
    cov_px2: ArrayLike, floor_px2: float, sigma_cap_px: float
) -> NDArray[np.float64]:
    """(xx, xy, yy) covariances (..., 3) → 2×2 matrices (..., 2, 2) with floor added and σ capped.

    The floor is added to the diagonal; the eigenvalues are then clipped to [1e-6, σ_cap²] so the
    Gaussian is never wider than the cap along any axis (and never singular).
    """
    return cov_matrix(regularised_cov_wire(cov_px2, floor_px2, sigma_cap_px))


def _gauss(d: NDArray[np.float64], precision: NDArray[np.float64]) -> NDArray[np.float64]:
    """exp(−½ dᵀΣ⁻¹d), zero beyond 3σ. d: (..., 2); precision: Σ⁻¹ as (xx, xy, yy) (..., 3)."""
    m2 = (
        precision[..., 0] * d[..., 0] ** 2
        + 2 * precision[..., 1] * d[..., 0] * d[..., 1]
        + precision[..., 2] * d[..., 1] ** 2
    )
    return np.where(m2 <= FEEDBACK_TRUNCATE_SIGMA**2, np.exp(-0.5 * m2), 0.0)


def render_feedback_heatmaps(
    uv: ArrayLike,
    cov: ArrayLike,
    shape: tuple[int, int],
    floor_px2: float = FEEDBACK_FLOOR_HM_PX2,
    sigma_cap_px: float = FEEDBACK_SIGMA_CAP_HM_PX,
    valid: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Feedback heatmaps, one Gaussian (peak 1) per joint, in heatmap pixel coordinates.

    uv: (J, 2) joint centres (x, y) in heatmap px; cov: (J, 3) as (xx, xy, yy) in heatmap px²;
    shape: (h, w); valid: (J,) bool, invalid joints give an all-zero map. Returns (J, h, w).
    """
    uv_a = np.asarray(uv, dtype=np.float64)
    precision = regularised_precision_wire(cov, floor_px2, sigma_cap_px)  # (J, 3)
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.stack([xs[None] - uv_a[:, 0, None, None], ys[None] - uv_a[:, 1, None, None]], axis=-1)
    H = _gauss(d, precision[:, None, None])
    if valid is not None:
        H = H * np.asarray(valid, dtype=bool)[:, None, None]
    return np.where(np.isfinite(H), H, 0.0)


def feedback_density_at(
    uv_query: ArrayLike,
    uv_fb: ArrayLike,
    cov_fb: ArrayLike,
    floor_px2: float = FEEDBACK_FLOOR_HM_PX2,
    sigma_cap_px: float = FEEDBACK_SIGMA_CAP_HM_PX,
) -> NDArray[np.float64]:
    """The feedback Gaussian of `render_feedback_heatmaps` evaluated at arbitrary points.

    uv_query: (..., 2); uv_fb: (..., 2); cov_fb: (..., 3) as (xx, xy, yy) — all broadcastable, same
    pixel units as floor/cap. Returns the broadcast shape (...) in [0, 1]; NaN points give 0.
    """
    precision = regularised_precision_wire(cov_fb, floor_px2, sigma_cap_px)
    d = np.asarray(uv_query, dtype=np.float64) - np.asarray(uv_fb, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        g = _gauss(d, precision)
    return np.where(np.isfinite(g), g, 0.0)


def box_iou(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """IoU of boxes a (N, 4) and b (M, 4), as x0, y0, x1, y1 px → (N, M)."""
    A = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    B = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ix = np.clip(np.minimum(A[:, None, 2], B[None, :, 2]) - np.maximum(A[:, None, 0], B[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(A[:, None, 3], B[None, :, 3]) - np.maximum(A[:, None, 1], B[None, :, 1]), 0, None)
    inter = ix * iy
    area_a = (A[:, 2] - A[:, 0]) * (A[:, 3] - A[:, 1])
    area_b = (B[:, 2] - B[:, 0]) * (B[:, 3] - B[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def match_feedback(
    det_boxes: ArrayLike, fb_boxes: ArrayLike, min_iou: float = FEEDBACK_MIN_IOU
) -> NDArray[np.int64]:
    """Hungarian assignment of feedback boxes to detection boxes maximising total IoU.

    det_boxes: (N, 4); fb_boxes: (M, 4). Returns (K, 2) pairs (detection index, feedback index),
    only pairs with IoU ≥ min_iou, sorted by detection index.
    """
    iou = box_iou(det_boxes, fb_boxes)
    if iou.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    rows, cols = linear_sum_assignment(-iou)
    keep = iou[rows, cols] >= min_iou
    return np.stack([rows[keep], cols[keep]], axis=1).astype(np.int64)


def fresh_feedback(
    feedback: Feedback | None, capture_time_s: float, settings: FeedbackSettings
) -> list[FeedbackPerson]:
    """The feedback persons usable for a frame captured at `capture_time_s` (else an empty list).

    Feedback is predicted for `Feedback.capture_time_s`; it is ignored when that time is more than
    `max_age_s` before (stale) or after (predicted for a frame far ahead) this frame's capture time.
    """
    if feedback is None or not settings.enabled:
        return []
    if abs(capture_time_s - feedback.capture_time_s) > settings.max_age_s:
        return []
    return list(feedback.persons)


@dataclass(frozen=True)
class FeedbackArrays:
    """Feedback persons as arrays. P persons, 17 COCO joints.

    box_px: (P, 4); uv_px: (P, 17, 2); cov_px2: (P, 17, 3) (xx, xy, yy); conf: (P, 17);
    occluded: (P, 17) bool; valid: (P, 17) bool (confidence > 0 and finite); track_id: (P,).
    """

    box_px: NDArray[np.float64]
    uv_px: NDArray[np.float64]
    cov_px2: NDArray[np.float64]
    conf: NDArray[np.float64]
    occluded: NDArray[np.bool_]
    valid: NDArray[np.bool_]
    track_id: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.box_px.shape[0])


def feedback_arrays(persons: Sequence[FeedbackPerson]) -> FeedbackArrays:
    """Stack feedback persons into arrays (see FeedbackArrays)."""
    P = len(persons)
    box = np.array([p.box_px for p in persons], dtype=np.float64).reshape(P, 4)
    uv = np.array([p.uv_px for p in persons], dtype=np.float64).reshape(P, N_COCO, 2)
    cov = np.array([p.cov_px2 for p in persons], dtype=np.float64).reshape(P, N_COCO, 3)
    conf = np.array([p.confidence for p in persons], dtype=np.float64).reshape(P, N_COCO)
    occ = np.array([p.occluded for p in persons], dtype=bool).reshape(P, N_COCO)
    valid = (conf > 0) & np.all(np.isfinite(uv), axis=-1) & np.all(np.isfinite(cov), axis=-1)
    tid = np.array([p.track_id for p in persons], dtype=np.int64).reshape(P)
    return FeedbackArrays(box, uv, cov, conf, occ, valid, tid)


def feedback_person_percept(
    fb: FeedbackArrays, p: int, settings: FeedbackSettings, conf_threshold: float = JOINT_CONF_THRESHOLD
) -> PersonPercept | None:
    """A percept for feedback person p that no local detection matched (the sensor knows who is hidden).

    Joint confidences are the feedback's × `added_conf_scale`, then thresholded; covariance is the
    feedback's (no floor: it is already in image pixels). None when no joint survives.
    """
    conf = np.where(fb.valid[p], fb.conf[p] * settings.added_conf_scale, 0.0)
    conf = np.where(conf >= conf_threshold, conf, 0.0)
    if not np.any(conf > 0):
        return None
    uv = np.where(fb.valid[p][:, None], fb.uv_px[p], 0.0)
    cov = np.where(fb.valid[p][:, None], fb.cov_px2[p], 0.0)
    return make_percept(fb.box_px[p], float(conf[conf > 0].mean()), uv, conf, cov)


def cov_iso(sigma_px: ArrayLike) -> NDArray[np.float64]:
    """Isotropic covariances (..., 3) as (σ², 0, σ²) from σ (...), px²."""
    s2 = np.asarray(sigma_px, dtype=np.float64) ** 2
    return np.stack([s2, np.zeros_like(s2), s2], axis=-1)


def make_percepts(
    box_px: ArrayLike,
    score: ArrayLike,
    uv_px: ArrayLike,
    conf: ArrayLike,
    cov_px2: ArrayLike,
) -> list[PersonPercept]:
    """Build api PersonPercepts for P persons at once (checked together, no per-element lists),
    clipping confidences and scores into [0, 1] and ordering the box corners.

    box_px: (P, 4); score: (P,); uv_px: (P, 17, 2); conf: (P, 17); cov_px2: (P, 17, 3). Non-finite
    values become 0 (invalid joint).
    """
    box, uv, cov = (np.asarray(a, dtype=np.float64) for a in (box_px, uv_px, cov_px2))
    box = box.reshape(-1, 4)
    box = np.concatenate([np.minimum(box[:, :2], box[:, 2:]), np.maximum(box[:, :2], box[:, 2:])], axis=1)
    # np.where rather than np.nan_to_num: the same values at a fifth of the cost on these small arrays.
    conf = np.asarray(conf, dtype=np.float64)
    return PersonPercept.list_from_arrays(
        box, np.clip(np.asarray(score, dtype=np.float64).reshape(-1), 0.0, 1.0),
        np.where(np.isfinite(uv), uv, 0.0),
        np.clip(np.where(np.isnan(conf), 0.0, conf), 0.0, 1.0),
        np.where(np.isfinite(cov), cov, 0.0),
    )


def make_percept(
    box_px: ArrayLike,
    score: float,
    uv_px: NDArray[np.float64],
    conf: NDArray[np.float64],
    cov_px2: NDArray[np.float64],
) -> PersonPercept:
    """One person of `make_percepts`: uv_px (17, 2), conf (17,), cov_px2 (17, 3)."""
    return make_percepts(np.asarray(box_px, dtype=np.float64)[None], [score], np.asarray(uv_px)[None],
                         np.asarray(conf)[None], np.asarray(cov_px2)[None])[0]
