"""Which cameras a run cannot calibrate, and why (instead of returning their guess as a result).

A camera is constrained when it has enough keypoint observations in optimised hypotheses and
is connected to the reference camera through a chain of cameras that saw the same persons.

Once a joint solve (bundle.py) has run, the run's result builds on its poses, and a camera counts
as constrained only when the latest solve took it: enough projection factors there (engine's
`bundle_min_factors`) and tied to the reference. A camera it left out keeps an earlier estimate
(mostly the online filter's, whose σ the queue's reuse of hypotheses makes overconfident), and one
placed by resection after it (engine.resect_cameras) is not calibrated until a solve takes it there.
`smartedge bench calib`'s lab with 1 person (15 Hz): in seed 1 a camera with 8 filtered detections,
53 factors in the end solve, was 8.08° off its true pose while its σ said 1.22°, and the run called it
constrained. In seed 8 a camera the cycles never took (no overlap) had 263 factors in the end solve,
which placed it 0.067 m / 0.35° off with a σ of 0.17 m / 0.86°, and the run called it unconstrained.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

# Fewer projection factors than this leave a 6-DoF pose poorly determined (each gives 2 equations;
# keypoints of a few persons are nearly coplanar).
MIN_OBSERVATIONS: Final = 30


def components(adjacency: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Connected-component label (C,) of each node of a symmetric (C, C) adjacency."""
    C = adjacency.shape[0]
    label = np.full(C, -1, dtype=np.int64)
    for start in range(C):
        if label[start] >= 0:
            continue
        label[start] = start
        frontier = [start]
        while frontier:
            nxt = np.nonzero(adjacency[frontier].any(axis=0) & (label < 0))[0]
            label[nxt] = start
            frontier = nxt.tolist()
    return label


@dataclass(frozen=True)
class SolveSupport:
    """What the latest joint solve rested on: taken (C,) the cameras whose pose it took (the solve's own
    decision, engine._solve_bundle; the reference is not among them), factors (C,) projection factors
    per camera, co_observed (C, C) cameras that shared a landmark in it, min_factors the fewest it takes
    a camera's pose from (these three only say why a camera was not taken); resected_since (C,): cameras
    resection has moved since (None: none)."""

    taken: NDArray[np.bool_]
    factors: NDArray[np.int64]
    co_observed: NDArray[np.bool_]
    min_factors: int
    resected_since: NDArray[np.bool_] | None = None


def unconstrained_cameras(
    camera_ids: Sequence[str], ref_index: int, detections: NDArray[np.int64], observations: NDArray[np.int64],
    co_observed: NDArray[np.bool_], min_observations: int = MIN_OBSERVATIONS, solve: SolveSupport | None = None,
) -> dict[str, str]:
    """{camera id: reason} for every camera the run cannot calibrate.

    detections (C,): persons that passed the filter per camera; observations (C,): projection
    factors per camera over all cycles; co_observed (C, C): cameras that shared a landmark in them;
    solve: the latest joint solve's support (None before the first); then a camera is constrained
    exactly when that solve took it and resection has not moved it since.
    """
    factors = observations if solve is None else solve.factors
    least = min_observations if solve is None else solve.min_factors
    label = components((co_observed if solve is None else solve.co_observed) | np.eye(len(camera_ids), dtype=bool))
    where = "" if solve is None else " in the joint solve"
    ref = camera_ids[ref_index]
    out: dict[str, str] = {}
    for c, cid in enumerate(camera_ids):
        if c == ref_index:
            if factors[c] == 0:
                out[cid] = "reference camera: no person seen together with another camera"
            continue
        if detections[c] == 0:
            out[cid] = "no person seen (none passed the frameset filter)"
        elif solve is not None and solve.resected_since is not None and solve.resected_since[c]:
            out[cid] = "placed by resection after the latest joint solve, not yet solved jointly at that pose"
        elif solve is not None and solve.taken[c]:
            continue
        elif factors[c] == 0 and observations[c] == 0:
            out[cid] = "persons seen, but never by another camera at the same time (no overlap)"
        elif factors[c] > 0 and label[c] != label[ref_index]:
            group = [camera_ids[i] for i in np.nonzero(label == label[c])[0]]
            out[cid] = (f"camera graph disconnected: its group {group} shares no person with the "
                        f"reference camera {ref}'s")
        elif factors[c] < least:
            out[cid] = f"too few views: {int(factors[c])} keypoint observations{where} (< {least})"
            if solve is not None:
                out[cid] += ", which did not take its pose"
        elif solve is not None:
            out[cid] = "the joint solve did not take its pose"
    return out
