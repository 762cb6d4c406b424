"""Feedback fusion for keypoint candidates (no heatmap at hand), and their covariance model.

A candidate is a heatmap local maximum reduced to (location, score c). To apply the heatmap fusion
formula of `feedback_fusion` to candidates we model the missing heatmaps:

- Detection heatmap model: every candidate k is an isotropic Gaussian bump of amplitude c_k and
  standard deviation σ_k = σ(c_k) (below); the detection heatmap at a point q is the maximum of the
  bumps, H_det(q) = max_k c_k·exp(−|q − u_k|²/(2σ_k²)). At a candidate's own location this is ≈ c_k.
- Feedback heatmap: the feedback Gaussian (peak 1, covariance + floor, σ capped, 3σ support)
  evaluated at the point, `feedback_density_at`; with several feedback persons the maximum.
- Re-scoring: each candidate's score becomes fuse(c_k, H_fb(u_k)).
- Feedback candidate: the feedback peak u_fb becomes one more candidate with score
  fuse(H_det(u_fb), 1).

Candidate covariance (isotropic, from confidence): σ(c) = clip(σ₁ / max(c, c_min), σ_min, σ_max).
σ₁ is the detector's training-target σ in image pixels (the spread of a perfect, c = 1 peak); a
weaker peak is flatter and wider, so σ grows as 1/c; c_min = 0.30 (the joint threshold) keeps σ
finite, σ_min = 1 px, σ_max = the feedback σ cap. Top-down heatmap regressors train with σ = 2
heatmap px (SimpleBaseline/HRNet, 64×48 maps of a 1.25× box crop); OpenPose with σ = 7 input px at
a 368 px net height. The perception modules convert those to image pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge_client.perception.feedback_fusion import (
    JOINT_CONF_THRESHOLD,
    feedback_density_at,
    fuse_heatmaps,
)

SIGMA_MIN_PX = 1.0


@dataclass(frozen=True)
class CandidateSigmaModel:
    """σ(c) = clip(sigma1_px / max(c, c_min), sigma_min_px, sigma_max_px), image px."""

    sigma1_px: float
    sigma_max_px: float
    sigma_min_px: float = SIGMA_MIN_PX
    c_min: float = JOINT_CONF_THRESHOLD

    def sigma(self, conf: ArrayLike) -> NDArray[np.float64]:
        """σ in px for confidences (...) → (...)."""
        c = np.maximum(np.asarray(conf, dtype=np.float64), self.c_min)
        return np.clip(self.sigma1_px / c, self.sigma_min_px, self.sigma_max_px)


def detection_heatmap_at(
    uv_query: ArrayLike, uv_cand: ArrayLike, conf: ArrayLike, sigma_px: ArrayLike
) -> NDArray[np.float64]:
    """Modelled detection heatmap max_k c_k·exp(−|q − u_k|²/(2σ_k²)) at query points.

    uv_query: (..., Q, 2); uv_cand: (..., K, 2); conf, sigma_px: (..., K). Returns (..., Q); 0 when
    K = 0. Candidates with c ≤ 0 or non-finite locations contribute nothing.
    """
    q = np.asarray(uv_query, dtype=np.float64)
    u = np.asarray(uv_cand, dtype=np.float64)
    c = np.asarray(conf, dtype=np.float64)
    s = np.asarray(sigma_px, dtype=np.float64)
    if u.shape[-2] == 0:
        return np.zeros(np.broadcast_shapes(q.shape[:-1], u.shape[:-2] + (1,)))
    d2 = np.sum((q[..., :, None, :] - u[..., None, :, :]) ** 2, axis=-1)  # (..., Q, K)
    with np.errstate(invalid="ignore"):
        bumps = c[..., None, :] * np.exp(-0.5 * d2 / s[..., None, :] ** 2)
    bumps = np.where(np.isfinite(bumps) & (c[..., None, :] > 0), bumps, 0.0)
    return bumps.max(axis=-1)


@dataclass(frozen=True)
class FusedCandidates:
    """Result of re-scoring N detected candidates against P feedback points of the same joint.

    score: (..., N) fused score of each detected candidate (0 where it had none);
    density: (..., N, P) feedback Gaussian of point p at candidate n (how well p explains n);
    fb_score: (..., P) fused score of each feedback peak as a candidate (0 where invalid);
    fb_h_det: (..., P) modelled detection heatmap at each feedback peak.
    """

    score: NDArray[np.float64]
    density: NDArray[np.float64]
    fb_score: NDArray[np.float64]
    fb_h_det: NDArray[np.float64]


def fuse_candidates(
    uv: ArrayLike,
    conf: ArrayLike,
    sigma_px: ArrayLike,
    fb_uv: ArrayLike,
    fb_cov: ArrayLike,
    fb_valid: ArrayLike,
    alpha: float,
    beta: float,
    floor_px2: float,
    sigma_cap_px: float,
) -> FusedCandidates:
    """Re-score candidates with the heatmap fusion formula and score the feedback peaks.

    uv: (..., N, 2) candidate px; conf: (..., N); sigma_px: (..., N) their modelled σ;
    fb_uv: (..., P, 2); fb_cov: (..., P, 3) (xx, xy, yy) px²; fb_valid: (..., P) bool.
    floor_px2, sigma_cap_px: feedback Gaussian floor and cap, in the same image pixels.
    With no valid feedback point the scores are exactly the input confidences.
    """
    u = np.asarray(uv, dtype=np.float64)
    c = np.asarray(conf, dtype=np.float64)
    fu = np.asarray(fb_uv, dtype=np.float64)
    fc = np.asarray(fb_cov, dtype=np.float64)
    fv = np.asarray(fb_valid, dtype=bool)
    # Invalid feedback entries may hold NaN; neutral values keep the linear algebra finite.
    fu = np.where(fv[..., None], fu, 0.0)
    fc = np.where(fv[..., None], fc, np.array([1.0, 0.0, 1.0]))
    dens = feedback_density_at(u[..., :, None, :], fu[..., None, :, :], fc[..., None, :, :],
                               floor_px2, sigma_cap_px)  # (..., N, P)
    dens = dens * fv[..., None, :] * (c > 0)[..., :, None]
    h_fb = dens.max(axis=-1) if dens.shape[-1] else np.zeros(c.shape)
    score = np.where(c > 0, fuse_heatmaps(c, h_fb, alpha, beta), 0.0)
    h_det = detection_heatmap_at(fu, u, c, sigma_px)  # (..., P)
    fb_score = np.where(fv, fuse_heatmaps(h_det, 1.0, alpha, beta), 0.0)
    return FusedCandidates(score=score, density=dens, fb_score=fb_score, fb_h_det=h_det)
