"""The benchmarks' 2D matching of a sensor's percepts to the true persons (bench sim and bench map)."""

from __future__ import annotations

import numpy as np

from api.messages import PersonPercept
from smartedge.bench.sim import MATCH_GATE_2D_PX, match_percepts_2d


def percept(uv: np.ndarray, conf: float = 0.9) -> PersonPercept:
    return PersonPercept(box_px=[0, 0, 1, 1], score=0.9, uv_px=uv.tolist(), confidence=[conf] * 17,
                         cov_px2=[[4.0, 0.0, 4.0]] * 17)


def test_percepts_are_matched_to_their_persons_whatever_the_order() -> None:
    rng = np.random.default_rng(0)
    gt = np.stack([rng.uniform(0, 100, (17, 2)), rng.uniform(400, 500, (17, 2))])  # (2, 17, 2)
    persons = [percept(gt[1] + 2.0), percept(gt[0] - 1.0)]
    d, valid, pairs = match_percepts_2d(persons, gt, np.ones((2, 17), dtype=bool))
    assert sorted(pairs) == [(0, 1), (1, 0)]
    assert np.allclose(d[1, 0], np.hypot(2.0, 2.0)) and valid.all()


def test_far_percepts_and_undetected_joints_are_not_matched() -> None:
    gt = np.zeros((1, 17, 2))
    far = percept(gt[0] + MATCH_GATE_2D_PX + 1.0)
    hidden = percept(gt[0], conf=0.0)  # no detected joint: no shared joints to compare
    _, valid, pairs = match_percepts_2d([far, hidden], gt, np.ones((1, 17), dtype=bool))
    assert pairs == [] and not valid[1].any()
