"""Keypoints from heatmaps: sub-pixel peaks, confidences, 2×2 covariances, and the crop ↔ image maps.

Frames: *heatmap* pixels (h × w, one per model output cell), *crop* pixels (the model input,
`stride` crop pixels per heatmap pixel) and *image* pixels (the full distorted frame). Pixel
coordinates have their origin at the centre of the top-left pixel (api/camera.py). MediaPipe maps
heatmap cell c to the normalised coordinate c / w (RefineLandmarksFromHeatmap), i.e. corner-origin
crop coordinate stride·c, so in our centre-origin pixels cell c sits at stride·c − 0.5. Measured on
the test photos: BlazePose's heatmap peaks then agree with its own regressed landmarks within
≈ 1 crop px, against ≈ 2.3 px with the cell-centre convention stride·c + (stride − 1)/2.
A crop is tied to the image by a 2×3 affine `A_img_crop` (p_img = A[:, :2] @ p_crop + A[:, 2]),
which carries rotation and scale, so covariances map back as Σ_img = L Σ_crop Lᵀ with L = A[:, :2].

Covariance (reference parameters, "keypoint covariance"): the confidence-weighted second moment of
the heatmap pixels ≥ 0.05 in a 31×31 window, taken about the sub-pixel peak instead of the mean.
Truncating a Gaussian at a threshold shrinks that moment by a known factor (see
`truncation_factor`); we divide it out so a Gaussian heatmap gives back its own covariance.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

COV_THRESHOLD: Final = 0.05  # reference parameters, "keypoint covariance": heatmap pixels ≥ 0.05
COV_WINDOW: Final = 31  # reference parameters: 31×31 window
# A peak one heatmap pixel wide still has the quantisation variance of a uniform pixel (1/12 px²).
COV_FLOOR_HM_PX2: Final = 1.0 / 12.0

F64 = NDArray[np.float64]


def subpixel_peaks(heatmaps: NDArray[np.floating]) -> tuple[F64, F64]:
    """Peak of every heatmap with sub-pixel refinement.

    heatmaps: shape (..., h, w). Returns (uv_hm (..., 2) as x, y in heatmap pixels, conf (...) = the
    peak value). Refinement: one Newton step on the log-heatmap's 2-D quadratic from the 3×3
    neighbourhood (gradient and Hessian by central differences) — exact for a Gaussian peak of any
    orientation, where per-axis parabolas are biased by the cross term. The step is clipped to
    ±0.5 px and skipped at the border or where the Hessian is not negative definite.
    """
    H = np.asarray(heatmaps, dtype=np.float64)
    h, w = H.shape[-2:]
    flat = H.reshape(*H.shape[:-2], h * w)
    idx = np.argmax(flat, axis=-1)
    conf = np.take_along_axis(flat, idx[..., None], axis=-1)[..., 0]
    y, x = np.divmod(idx, w)
    logf = np.log(np.maximum(flat, 1e-9))

    def at(dy: int, dx: int) -> F64:
        yy, xx = np.clip(y + dy, 0, h - 1), np.clip(x + dx, 0, w - 1)
        return np.take_along_axis(logf, (yy * w + xx)[..., None], axis=-1)[..., 0]

    c = at(0, 0)
    gx, gy = 0.5 * (at(0, 1) - at(0, -1)), 0.5 * (at(1, 0) - at(-1, 0))
    hxx = at(0, 1) - 2 * c + at(0, -1)
    hyy = at(1, 0) - 2 * c + at(-1, 0)
    hxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    det = hxx * hyy - hxy * hxy
    ok = (hxx < 0) & (det > 1e-12) & (x > 0) & (x < w - 1) & (y > 0) & (y < h - 1)
    safe = np.where(ok, det, 1.0)
    dx = np.where(ok, -(hyy * gx - hxy * gy) / safe, 0.0)
    dy = np.where(ok, -(hxx * gy - hxy * gx) / safe, 0.0)
    return np.stack([x + np.clip(dx, -0.5, 0.5), y + np.clip(dy, -0.5, 0.5)], axis=-1), conf


def truncation_factor(peak: F64, threshold: float) -> F64:
    """E[moment | h ≥ t] / Σ for a 2-D Gaussian heatmap of peak value p truncated at value t.

    With m² the squared Mahalanobis distance (χ² with 2 dof), h ≥ t ⇔ m² ≤ c = 2·ln(p/t), and the
    weighted moment shrinks by f = (1 − (1 + c/2)·e^(−c/2)) / (1 − e^(−c/2)) — the weights being the
    heatmap values makes the weighted pixels a Gaussian of the same Σ. f → 1 as t/p → 0.
    """
    r = np.clip(threshold / np.maximum(peak, 1e-12), 1e-12, 0.999)  # e^(−c/2); peak ≤ t: unused
    return (1.0 - (1.0 - np.log(r)) * r) / (1.0 - r)


def heatmap_covariance(
    heatmaps: NDArray[np.floating],
    uv_hm: F64,
    threshold: float = COV_THRESHOLD,
    window: int = COV_WINDOW,
    floor_px2: float = COV_FLOOR_HM_PX2,
) -> F64:
    """2×2 covariance of every heatmap about its peak, heatmap px².

    heatmaps: (..., h, w); uv_hm: (..., 2) peaks (x, y) in heatmap px. The window (window × window)
    is centred on the rounded peak; pixels ≥ threshold weigh by their value. The moment is divided
    by `truncation_factor` and its eigenvalues are floored at `floor_px2`. A map whose peak is below
    the threshold gets the variance of a uniform window (window²/12) on the diagonal.
    Returns (..., 2, 2).
    """
    H = np.asarray(heatmaps, dtype=np.float64)
    lead = H.shape[:-2]
    h, w = H.shape[-2:]
    Hf = H.reshape(-1, h, w)
    uv = np.asarray(uv_hm, dtype=np.float64).reshape(-1, 2)
    r = window // 2
    off = np.arange(-r, r + 1)
    cx = np.rint(uv[:, 0]).astype(np.int64)
    cy = np.rint(uv[:, 1]).astype(np.int64)
    xs = cx[:, None] + off[None, :]  # (M, win)
    ys = cy[:, None] + off[None, :]
    inside = ((xs >= 0) & (xs < w))[:, None, :] & ((ys >= 0) & (ys < h))[:, :, None]  # (M, win, win)
    m = np.arange(Hf.shape[0])[:, None, None]
    patch = Hf[m, np.clip(ys, 0, h - 1)[:, :, None], np.clip(xs, 0, w - 1)[:, None, :]]
    wgt = np.where(inside & (patch >= threshold), patch, 0.0)
    dx = xs[:, None, :] - uv[:, 0, None, None]
    dy = ys[:, :, None] - uv[:, 1, None, None]
    total = wgt.sum(axis=(1, 2))
    safe = np.where(total > 0, total, 1.0)
    sxx = (wgt * dx * dx).sum(axis=(1, 2)) / safe
    sxy = (wgt * dx * dy).sum(axis=(1, 2)) / safe
    syy = (wgt * dy * dy).sum(axis=(1, 2)) / safe
    S = np.stack([np.stack([sxx, sxy], -1), np.stack([sxy, syy], -1)], -2)
    peak = Hf.max(axis=(1, 2))
    S = S / truncation_factor(peak, threshold)[:, None, None]
    S = floor_eigenvalues(S, floor_px2)
    empty = (window * window / 12.0) * np.eye(2)
    S = np.where((total > 0)[:, None, None], S, empty)
    return S.reshape(*lead, 2, 2)


def floor_eigenvalues(S: F64, floor: float) -> F64:
    """Symmetric 2×2 matrices (..., 2, 2) with eigenvalues raised to at least `floor`."""
    wv, V = np.linalg.eigh(S)
    wv = np.maximum(wv, floor)
    return (V * wv[..., None, :]) @ np.swapaxes(V, -1, -2)


def heatmap_to_crop(uv_hm: F64, stride: float) -> F64:
    """Heatmap pixels (..., 2) → crop pixels (..., 2) (MediaPipe's convention, module docstring)."""
    return np.asarray(uv_hm, dtype=np.float64) * stride - 0.5


def crop_to_heatmap(uv_crop: F64, stride: float) -> F64:
    """Crop pixels (..., 2) → heatmap pixels (..., 2); inverse of `heatmap_to_crop`."""
    return (np.asarray(uv_crop, dtype=np.float64) + 0.5) / stride


def heatmap_affines(A_img_crop: F64, stride: float) -> F64:
    """Per-crop affines heatmap px → image px (N, 2, 3), composing `heatmap_to_crop` with A_img_crop."""
    L = A_img_crop[:, :, :2] * stride
    t = A_img_crop[:, :, 2] - 0.5 * A_img_crop[:, :, :2].sum(axis=-1)
    return np.concatenate([L, t[..., None]], axis=-1)


def apply_affine(A: F64, uv: F64) -> F64:
    """Points through per-crop affines. A: (N, 2, 3); uv: (N, J, 2) → (N, J, 2)."""
    return np.einsum("nij,nkj->nki", A[:, :, :2], uv) + A[:, None, :, 2]


def transform_covariance(A: F64, cov: F64) -> F64:
    """Covariances through the linear part of per-crop affines. A: (N, 2, 3); cov: (N, J, 2, 2)."""
    L = A[:, None, :, :2]
    return L @ cov @ np.swapaxes(L, -1, -2)


def invert_affine(A: F64) -> F64:
    """Inverse of affines (..., 2, 3) → (..., 2, 3)."""
    Linv = np.linalg.inv(A[..., :2])
    t = -np.einsum("...ij,...j->...i", Linv, A[..., 2])
    return np.concatenate([Linv, t[..., None]], axis=-1)


