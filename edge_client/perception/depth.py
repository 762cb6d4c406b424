"""Per-joint depth from a depth image aligned to the colour image (RGB-D sensors).

The depth image (H, W) holds the distance along the camera's +Z axis in millimetres (uint16, 0 =
no measurement), pixel-aligned with the colour image, so a keypoint's colour pixel (u, v) reads
the depth at the same pixel (origin at the centre of the top-left pixel, api/camera.py).

Per joint (reference parameters, "depth"): the median of the valid pixels (0.3–10 m) of the 5×5
window around the rounded keypoint; σ from their spread — 1.4826 × the median absolute deviation
(the standard deviation of a Gaussian, robust to the background pixels a window on a limb's edge
catches), floored at the depth quantisation. Joints without a confident keypoint, or with fewer
than `min_valid` valid pixels, get depth 0 and σ 0 (the wire's "none").
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

DEPTH_WINDOW: Final = 5
DEPTH_MIN_M: Final = 0.3
DEPTH_MAX_M: Final = 10.0
MIN_VALID: Final = 3  # valid pixels of the 25 a joint needs
MAD_TO_SIGMA: Final = 1.4826
QUANTUM_M: Final = 1e-3  # 1 mm steps: σ floor 1 mm / √12

F64 = NDArray[np.float64]


def joint_depths(
    depth_mm: NDArray[np.integer],
    uv_px: F64,
    conf: F64,
    window: int = DEPTH_WINDOW,
    valid_m: tuple[float, float] = (DEPTH_MIN_M, DEPTH_MAX_M),
    min_valid: int = MIN_VALID,
) -> tuple[F64, F64]:
    """Depth and its σ (metres) of every keypoint.

    depth_mm: (H, W) depth in mm, aligned to the colour image; uv_px: (..., 2) keypoints (x, y) in
    colour-image pixels; conf: (...) confidences (0 = no keypoint). Returns (depth_m (...),
    sigma_m (...)), both 0 where there is no depth.
    """
    D = np.asarray(depth_mm)
    h, w = D.shape
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(conf, dtype=np.float64).reshape(-1)
    lead = np.shape(conf)
    r = window // 2
    off = np.arange(-r, r + 1)
    cx = np.rint(np.nan_to_num(uv[:, 0], nan=-1e6)).clip(-1e6, 1e6).astype(np.int64)
    cy = np.rint(np.nan_to_num(uv[:, 1], nan=-1e6)).clip(-1e6, 1e6).astype(np.int64)
    xs = cx[:, None] + off[None, :]  # (M, win)
    ys = cy[:, None] + off[None, :]
    inside = ((xs >= 0) & (xs < w))[:, None, :] & ((ys >= 0) & (ys < h))[:, :, None]  # (M, win, win)
    patch = D[np.clip(ys, 0, h - 1)[:, :, None], np.clip(xs, 0, w - 1)[:, None, :]] * 1e-3  # m
    ok = inside & (patch >= valid_m[0]) & (patch <= valid_m[1]) & (c > 0)[:, None, None]
    vals = np.where(ok, patch, np.nan).reshape(len(c), -1)
    n = ok.reshape(len(c), -1).sum(axis=1)
    use = n >= min_valid
    depth = np.zeros(len(c))
    sigma = np.zeros(len(c))
    if use.any():
        v = vals[use]
        med = np.nanmedian(v, axis=1)
        mad = np.nanmedian(np.abs(v - med[:, None]), axis=1)
        depth[use] = med
        sigma[use] = np.maximum(MAD_TO_SIGMA * mad, QUANTUM_M / np.sqrt(12.0))
    return depth.reshape(lead), sigma.reshape(lead)
