"""The calibration bench's per-run figures."""

from __future__ import annotations

import math

import numpy as np

from smartedge.bench.calib import calibrated_errors


def _rig(n: int) -> np.ndarray:
    T = np.stack([np.eye(4)] * n)
    T[:, :3, 3] = np.random.default_rng(0).normal(size=(n, 3)) * 3.0
    return T


def test_the_unconstrained_cameras_neither_count_nor_move_the_alignment() -> None:
    T_true = _rig(6)
    T_est = T_true.copy()
    T_est[5, :3, 3] += [0.5, 0.0, 0.0]  # an unconstrained camera still at a wrong guess
    pos, rot = calibrated_errors(T_est, T_true, [f"c{i}" for i in range(6)], {"c5": "no person seen"})
    assert pos < 1e-9 and rot < 1e-4
    pos_all, _ = calibrated_errors(T_est, T_true, [f"c{i}" for i in range(6)], {})
    assert pos_all > 0.05  # counted, it is seen


def test_fewer_than_three_calibrated_cameras_give_nan() -> None:
    T = _rig(3)
    pos, rot = calibrated_errors(T, T, ["a", "b", "c"], {"c": "too few views"})
    assert math.isnan(pos) and math.isnan(rot)
