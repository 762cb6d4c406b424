"""The calibration bench's per-run figures."""

from __future__ import annotations

import math

import numpy as np

from smartedge.bench.calib import calibrated_mean


def test_the_calibrated_mean_leaves_out_the_unconstrained_cameras() -> None:
    err = np.array([0.01, 0.5, 0.03, 0.4])
    ids = ["cam_0", "cam_1", "cam_2", "cam_3"]
    unconstrained = {"cam_1": "no person seen (none passed the frameset filter)", "cam_3": "too few views"}
    assert calibrated_mean(err, ids, unconstrained) == np.mean([0.01, 0.03])
    assert calibrated_mean(err, ids, {}) == np.mean(err)


def test_the_calibrated_mean_of_a_run_that_calibrated_nothing_is_nan() -> None:
    assert math.isnan(calibrated_mean(np.array([0.2, 0.3]), ["a", "b"], {"a": "x", "b": "y"}))
