"""How much of each camera's image the run's person keypoints have covered.

The poses fit where people were seen: on Shelf, calibrated on frames 300–450 (two actors, each within
0.4 m), the end solve fits those frames better than the official calibration (2.71 against 2.91 px)
and the rest of the room worse (3.96 against 3.89 px held out). A grid of image cells tells the user
which cameras have seen people over too little of their view, while the run can still be extended.

    counts = cell_counts(camera, xn, conf, cameras, min_conf)      # (C, ROWS × COLS)
    share = covered_share(counts)                                   # (C,), NaN = no keypoint yet
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel

# The grid over each image: cells of 1/8 of its width and 1/6 of its height.
GRID_COLS: Final = 8
GRID_ROWS: Final = 6
# A cell counts as covered once it holds this share of the camera's keypoints: a relative floor, so that
# a few stray keypoints (a limb given to the wrong person) do not cover a cell, and so that a run's length
# (or a replay of the same frames) does not change the share.
CELL_MIN_SHARE: Final = 0.01
# Under this share a camera's calibration rests on a small part of its view. Shelf (seed 0, one pass of the
# frames): 300–450 cover 0.42 / 0.25 / 0.27 / 0.27 / 0.19 of cameras 0–4; the 75-frame windows of 451–600,
# whose calibrations match the official one held out (see bundle.py), cover 0.40–0.58 of every camera. The
# simulated lab, 180 s: with 2 people every camera ends over it (seed 0: 0.31–0.60); with one walker the
# fitted cameras under it ended 0.023 / 0.065 m off the truth (seeds 0 / 1) against 0.015 / 0.036 m for the rest.
LOW_COVERAGE: Final = 0.3


def image_cells(
    uv_px: NDArray[np.float64], width_px: float, height_px: float, cols: int = GRID_COLS, rows: int = GRID_ROWS,
) -> NDArray[np.int64]:
    """Grid cell (row × cols + col) of each image point uv_px (N, 2) in an image of width_px × height_px;
    −1 outside it (or NaN)."""
    ij = np.floor(uv_px / np.array([width_px, height_px]) * np.array([cols, rows]))
    inside = np.all(np.isfinite(ij), axis=1) & np.all((ij >= 0) & (ij < [cols, rows]), axis=1)
    cell = np.full(uv_px.shape[0], -1, dtype=np.int64)
    cell[inside] = (ij[inside, 1] * cols + ij[inside, 0]).astype(np.int64)
    return cell


def cell_counts(
    camera: NDArray[np.int64], xn: NDArray[np.float64], conf: NDArray[np.float64], cameras: Sequence[CameraModel],
    min_conf: float, cols: int = GRID_COLS, rows: int = GRID_ROWS,
) -> NDArray[np.int64]:
    """Keypoints per camera and grid cell (C, rows × cols) of views camera (V,) with normalised, undistorted
    keypoints xn (V, J, 2) and confidences conf (V, J), counting those from min_conf; each is placed where it
    lies in its camera's image (cameras (C,): distortion and intrinsics)."""
    counts = np.zeros((len(cameras), rows * cols), dtype=np.int64)
    v, j = np.nonzero(conf >= min_conf)
    for c in np.unique(camera[v]).tolist():
        mine = camera[v] == c
        model = cameras[c]
        rays = xn[v[mine], j[mine]]
        uv = model.project_camera(np.concatenate([rays, np.ones((rays.shape[0], 1))], axis=1))
        cell = image_cells(uv, model.width_px, model.height_px, cols, rows)
        counts[c] = np.bincount(cell[cell >= 0], minlength=rows * cols)
    return counts


def covered_share(counts: NDArray[np.int64], min_share: float = CELL_MIN_SHARE) -> NDArray[np.float64]:
    """Share of each camera's cells (counts (C, cells)) that hold at least min_share of its keypoints;
    NaN for a camera without keypoints."""
    total = counts.sum(axis=1, keepdims=True)
    share = np.mean(counts >= min_share * total, axis=1)
    return np.where(total[:, 0] > 0, share, np.nan)


def coverage_advice(share: float) -> str | None:
    """What to tell the user about a camera whose keypoints cover `share` of its image (None: nothing)."""
    if not np.isfinite(share) or share >= LOW_COVERAGE:
        return None
    return (f"people seen in only {share:.0%} of its image: the pose fits where they stood and may fit the rest "
            "of the room worse; have people walk through all of this camera's view")
