"""The Shelf loop in one process (bench shelf's run_offline): the sensors' bottom-up perception uses the
feedback of the previous frameset; a PCP floor both ways on a short window. Skipped without the data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from smartedge.bench.pcp import load_ground_truth, pcp
from smartedge.bench.shelf import GT_FILE, run_offline

SHELF = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "shelf"
FIRST, LAST = 300, 340

pytestmark = pytest.mark.skipif(not (SHELF / GT_FILE).exists(), reason="Shelf data absent")


def test_offline_loop_with_and_without_feedback_keeps_its_pcp() -> None:
    gt = {f: g for f, g in load_ground_truth(SHELF / GT_FILE).items() if FIRST <= f <= LAST}
    scores, joints = {}, {}
    for feedback in (False, True):
        predictions, wall_ms, cpu_ms = run_offline(SHELF, feedback, FIRST, LAST)
        assert sorted(predictions) == list(range(FIRST, LAST + 1))
        assert len(wall_ms) == len(cpu_ms) == LAST - FIRST + 1
        # one thread's CPU time cannot exceed the wall time it ran (0.1 ms for clock granularity)
        assert all(0.0 < c <= w + 0.1 for c, w in zip(cpu_ms, wall_ms, strict=True))
        scores[feedback] = pcp(predictions, gt)["avg"]
        joints[feedback] = np.concatenate([j for f in predictions for _, j in predictions[f]])
    # Measured on 300-340: 97.4 both ways (deterministic) (the misses are actor3's right arm in frames 300-312,
    # where every view agrees on an elbow 15-20 cm from the ground truth).
    assert scores[False] is not None and scores[False] >= 97.0, scores
    assert scores[True] is not None and scores[True] >= 97.0, scores
    # The feedback reached the sensors and changed what they sent (not two identical runs).
    assert joints[True].shape != joints[False].shape or not np.allclose(joints[True], joints[False],
                                                                       equal_nan=True)
