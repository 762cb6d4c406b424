"""Which cameras a run cannot calibrate, and why (instead of returning their guess as a result).

A camera is constrained when it has enough keypoint observations in optimised hypotheses and
is connected to the reference camera through a chain of cameras that saw the same persons.
"""

from __future__ import annotations

from collections.abc import Sequence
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


def unconstrained_cameras(
    camera_ids: Sequence[str], ref_index: int, detections: NDArray[np.int64], observations: NDArray[np.int64],
    co_observed: NDArray[np.bool_], min_observations: int = MIN_OBSERVATIONS,
) -> dict[str, str]:
    """{camera id: reason} for every camera the run cannot calibrate.

    detections (C,): persons that passed the filter per camera; observations (C,): projection
    factors per camera over all cycles; co_observed (C, C): cameras that shared a landmark.
    """
    label = components(co_observed | np.eye(len(camera_ids), dtype=bool))
    ref = camera_ids[ref_index]
    out: dict[str, str] = {}
    for c, cid in enumerate(camera_ids):
        if c == ref_index:
            if observations[c] == 0:
                out[cid] = "reference camera: no person seen together with another camera"
            continue
        if detections[c] == 0:
            out[cid] = "no person seen (none passed the frameset filter)"
        elif observations[c] == 0:
            out[cid] = "persons seen, but never by another camera at the same time (no overlap)"
        elif label[c] != label[ref_index]:
            group = [camera_ids[i] for i in np.nonzero(label == label[c])[0]]
            out[cid] = (f"camera graph disconnected: its group {group} shares no person with the "
                        f"reference camera {ref}'s")
        elif observations[c] < min_observations:
            out[cid] = f"too few views: {int(observations[c])} keypoint observations (< {min_observations})"
    return out
