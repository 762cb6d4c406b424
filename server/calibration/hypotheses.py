"""Stage 3: the queue of person hypotheses between preprocessing and optimisation, and the
selection of a well-spread subset for each cycle (reference parameters, "hypothesis selection")."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from server.calibration.filter import TORSO, CalibrationDetections
from server.calibration.landmarks import projection_matrices, triangulate


@dataclass(frozen=True)
class Hypothesis:
    """One person seen by V ≥ 2 cameras at one time.

    camera: (V,) run camera indices; xn: (V, 17, 2) normalised keypoints; conf: (V, 17) (0 = none);
    cov_n: (V, 17, 2, 2); centre_world_m: (3,) torso centre triangulated with the estimate of the
    time it was made; time_s: capture time, s; track_id: (V,) the detections' local track ids
    (−1 = none).
    """

    time_s: float
    camera: NDArray[np.int64]
    xn: NDArray[np.float64]
    conf: NDArray[np.float64]
    cov_n: NDArray[np.float64]
    centre_world_m: NDArray[np.float64]
    track_id: NDArray[np.int64]

    @property
    def mixed(self) -> bool:
        """Its views carry different known track ids (only meaningful where the source sets them)."""
        ids = self.track_id[self.track_id >= 0]
        return bool(ids.size and np.any(ids != ids[0]))


def make_hypotheses(
    det: CalibrationDetections, groups: Sequence[list[int]], T_world_camera: NDArray[np.float64]
) -> list[Hypothesis]:
    """Hypotheses from associated detection groups; groups whose torso does not triangulate are dropped."""
    if not groups:
        return []
    C = T_world_camera.shape[0]
    H = len(groups)
    xn = np.zeros((H, C, len(TORSO), 2))
    conf = np.zeros((H, C, len(TORSO)))
    for h, rows in enumerate(groups):
        xn[h, det.camera[rows]] = det.xn[rows][:, TORSO]
        conf[h, det.camera[rows]] = det.conf[rows][:, TORSO]
    centres = np.nanmean(triangulate(xn, conf, projection_matrices(T_world_camera)), axis=1)  # (H, 3)
    out = []
    for h, rows in enumerate(groups):
        if not np.all(np.isfinite(centres[h])):
            continue
        r = np.asarray(rows)
        out.append(Hypothesis(det.time_s, det.camera[r], det.xn[r], det.conf[r], det.cov_n[r], centres[h],
                              det.track_id[r]))
    return out


class HypothesisQueue:
    """Bounded FIFO of hypotheses (oldest dropped first)."""

    def __init__(self, maxlen: int) -> None:
        self._items: deque[Hypothesis] = deque(maxlen=maxlen)
        self.added_total = 0

    def extend(self, hyps: Sequence[Hypothesis]) -> None:
        self._items.extend(hyps)
        self.added_total += len(hyps)

    def __len__(self) -> int:
        return len(self._items)

    def items(self) -> list[Hypothesis]:
        return list(self._items)


def biased_permutation(n: int, newer_bias: float, rng: np.random.Generator) -> NDArray[np.int64]:
    """A random order of n items (0 = oldest) where newer ones tend to come first: weighted
    sampling without replacement (Efraimidis–Spirakis keys u^(1/w)), weights rising linearly from
    1 (oldest) to `newer_bias` (newest)."""
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    w = 1.0 + (newer_bias - 1.0) * np.arange(n) / max(n - 1, 1)
    keys = np.log(rng.random(n)) / w
    return np.argsort(-keys).astype(np.int64)


def select_spaced(
    centres_m: NDArray[np.float64], order: NDArray[np.int64], n_max: int, min_spacing_m: float
) -> list[int]:
    """Take items in `order` whose centre (N, 3) is ≥ min_spacing_m from every one taken, up to n_max."""
    chosen: list[int] = []
    for i in order:
        if chosen and np.min(np.linalg.norm(centres_m[chosen] - centres_m[i], axis=-1)) < min_spacing_m:
            continue
        chosen.append(int(i))
        if len(chosen) == n_max:
            break
    return chosen

