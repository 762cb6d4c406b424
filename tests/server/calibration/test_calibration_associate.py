from __future__ import annotations

import numpy as np
from shared_data import lab_world
from synthetic import perfect_frameset

from server.calibration.associate import associate, implied_heights_m
from server.calibration.config import CalibrationSettings
from server.calibration.filter import TORSO, filter_frameset
from server.calibration.landmarks import projection_matrices, reprojection_norm, triangulate


def test_implied_heights_of_a_model_torso() -> None:
    h = 1.8
    torso = np.array([[0.1753 * h / 2, 0, 1.5], [-0.1753 * h / 2, 0, 1.5],
                      [0.1526 * h / 2, 0, 1.5 - 0.2924 * h], [-0.1526 * h / 2, 0, 1.5 - 0.2924 * h]])
    np.testing.assert_allclose(implied_heights_m(torso), [h, h, h])


def test_noise_free_people_are_grouped_without_mixing_persons() -> None:
    world = lab_world(2, 3)
    ids = sorted(world.cameras)
    index = {c: i for i, c in enumerate(ids)}
    T = np.stack([world.cameras[c].T_world_camera for c in ids])
    cams = {c: world.cameras[c].model for c in ids}
    settings = CalibrationSettings()
    n_groups = 0
    for f in range(0, 300, 15):
        det = filter_frameset(perfect_frameset(world, ids, f, 5.0), cams, index, settings)
        if det is None:
            continue
        for rows in associate(det, T, settings):
            n_groups += 1
            xn = np.zeros((1, len(ids), len(TORSO), 2))
            conf = np.zeros((1, len(ids), len(TORSO)))
            xn[0, det.camera[rows]] = det.xn[rows][:, TORSO]
            conf[0, det.camera[rows]] = 1.0
            X = triangulate(xn, conf, projection_matrices(T))
            err = reprojection_norm(X, xn, projection_matrices(T))[conf > 0]
            assert np.max(err) < 1e-6, f"frame {f}: views of different persons grouped ({np.max(err):.3f})"
    assert n_groups >= 20


def test_a_hypothesis_is_mixed_when_its_views_carry_different_track_ids() -> None:
    from server.calibration.hypotheses import Hypothesis

    def hyp(ids: list[int]) -> Hypothesis:
        v = len(ids)
        return Hypothesis(0.0, np.arange(v), np.zeros((v, 17, 2)), np.ones((v, 17)),
                          np.broadcast_to(np.eye(2), (v, 17, 2, 2)), np.zeros(3), np.array(ids))

    assert not hyp([3, 3, 3]).mixed
    assert hyp([3, 4]).mixed
    assert not hyp([-1, -1]).mixed and not hyp([-1, 2]).mixed  # unknown ids never count
