from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from shared_data import lab_world
from synthetic import perfect_frameset

from api.camera import CameraModel, Intrinsics
from server.calibration.associate import associate, implied_heights_m
from server.calibration.config import CalibrationSettings
from server.calibration.engine import CalibrationEngine
from server.calibration.filter import TORSO, CalibrationDetections, filter_frameset
from server.calibration.landmarks import projection_matrices, reprojection_norm, triangulate


def _model_torso(height_m: float) -> np.ndarray:
    """Shoulders l, r and hips l, r (4, 3) of a torso with the reference proportions, `height_m` tall,
    facing −y, shoulders 1.5 m up."""
    h = height_m
    return np.array([[0.1753 * h / 2, 0, 1.5], [-0.1753 * h / 2, 0, 1.5],
                     [0.1526 * h / 2, 0, 1.5 - 0.2924 * h], [-0.1526 * h / 2, 0, 1.5 - 0.2924 * h]])


def test_implied_heights_of_a_model_torso() -> None:
    np.testing.assert_allclose(implied_heights_m(_model_torso(1.8)), [1.8, 1.8, 1.8])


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


def _front_and_side_views(height_m: float, distance_m: float) -> tuple[CalibrationDetections, np.ndarray]:
    """A model torso (_model_torso) at the origin, seen face-on by a camera `distance_m` in front of it and
    side-on by one as far to its side: its detections and the true poses."""
    torso = _model_torso(height_m)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, :3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).T  # rows: its x, y, z axes; looks along +y
    T[1, :3, :3] = np.array([[0, 1, 0], [0, 0, -1], [-1, 0, 0]]).T  # looks along −x
    T[0, :3, 3], T[1, :3, 3] = [0, -distance_m, 1.2], [distance_m, 0, 1.2]
    xn = np.zeros((2, 17, 2))
    for c in range(2):
        p_cam = (np.linalg.inv(T[c]) @ np.c_[torso, np.ones(4)].T).T[:, :3]
        xn[c, TORSO] = p_cam[:, :2] / p_cam[:, 2:]
    conf = np.zeros((2, 17))
    conf[:, TORSO] = 1.0
    det = CalibrationDetections(0.0, np.arange(2), xn, conf, np.broadcast_to(np.eye(2), (2, 17, 2, 2)).copy(),
                                np.full(2, -1))
    return det, T


def test_the_reassociation_meets_a_tall_person_the_guess_s_scale_puts_past_the_height_range() -> None:
    settings = CalibrationSettings()
    det, T_true = _front_and_side_views(1.98, 20.0)
    assert [sorted(g) for g in associate(det, T_true, settings)] == [[0, 1]]
    # The guess's scale 5 % over metric: the person's rays, cut at 2.00 m of body height, end 0.8 m short of
    # it (1.1 m apart, over the 1.0 m gate); the re-association's 2.10 m reaches it.
    T_guess = T_true.copy()
    T_guess[:, :3, 3] *= 1.05
    assert associate(det, T_guess, settings) == []
    wide = settings.for_reassociation()
    assert wide.height_max_m == pytest.approx(2.10) and replace(wide, height_max_m=settings.height_max_m) == settings
    assert [sorted(g) for g in associate(det, T_guess, wide)] == [[0, 1]]


def test_the_engine_widens_the_height_range_for_the_end_solve_s_reassociation_only() -> None:
    det, T_true = _front_and_side_views(1.98, 20.0)
    T_guess = T_true.copy()
    T_guess[:, :3, 3] *= 1.05
    K = Intrinsics(K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], width_px=640, height_px=480)
    engine = CalibrationEngine({c: CameraModel(K, T_true[i]) for i, c in enumerate("ab")},
                               {c: T_guess[i] for i, c in enumerate("ab")}, CalibrationSettings(), "a")
    engine._archive_frame(det.content_key(), det)
    assert engine.reassociated() == []  # the periodic solves' (and the online) range
    assert [sorted(h.camera.tolist()) for h in engine.reassociated(final=True)] == [[0, 1]]
