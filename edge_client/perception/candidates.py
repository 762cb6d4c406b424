"""Raw per-joint keypoint candidates, before a sensor decides on one keypoint per joint.

Two forms reach perception:
- top-down (`TopDownCandidates`): a detected person box with up to K candidate locations per
  COCO joint (the simulated sensor produces these; a real heatmap's local maxima are the same);
- bottom-up (`BottomUpCandidates`): candidates per joint type for the whole image plus limb
  affinity scores between them (OpenPose output, e.g. the Shelf recordings).
Feedback fusion re-scores candidates and adds the feedback peak as one more candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass
class TopDownCandidates:
    """One detected person with K candidates per COCO joint.

    box_px: shape (4,) x0, y0, x1, y1 (distorted image pixels).
    uv_px: shape (17, K, 2) candidate pixels; conf: shape (17, K) in [0, 1], 0 = no candidate.
    Candidates of a joint are sorted by confidence, highest first.
    """

    box_px: NDArray[np.float64]
    score: float
    uv_px: NDArray[np.float64]
    conf: NDArray[np.float64]


@dataclass
class BottomUpCandidates:
    """Whole-image candidates of one frame in the detector's own joint set (e.g. BODY25).

    uv_px[j]: shape (n_j, 2); conf[j]: shape (n_j,); paf[l]: shape (n_a, n_b) affinity between
    the candidates of limb l's two joints (`limbs[l]` = (a, b) joint-type indices).
    """

    uv_px: list[NDArray[np.float64]]
    conf: list[NDArray[np.float64]]
    paf: list[NDArray[np.float64]]
    limbs: tuple[tuple[int, int], ...]
