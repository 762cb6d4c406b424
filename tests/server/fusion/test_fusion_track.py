"""Tracker: ids through a crossing and a 0.5 s gap, death after 1 s, KF prediction."""

from __future__ import annotations

import numpy as np
from fusion_synth import posed_body

from api.joints import N_BODY
from server.fusion.skeleton import SkeletonEstimate
from server.fusion.track import Tracker, cv_transition, cv_transitions


def _skel(bodies: np.ndarray, rng: np.random.Generator, noise_m: float = 0.01) -> SkeletonEstimate:
    K = bodies.shape[0]
    cov = np.tile(np.eye(3) * noise_m**2, (K, N_BODY, 1, 1))
    return SkeletonEstimate(bodies + rng.normal(0, noise_m, bodies.shape), cov, np.ones((K, N_BODY), bool))


def _step(tr: Tracker, bodies: np.ndarray, t: float, rng: np.random.Generator,
          noise_m: float = 0.01) -> dict[int, int]:
    """One update; returns {person index: track id}."""
    skel = _skel(bodies, rng, noise_m)
    a = tr.assign(skel.xyz_m, t)
    tr.update(t, a, skel, skel.xyz_m, np.full(skel.xyz_m.shape[:2], 0.9))
    out = {}
    for k in range(bodies.shape[0]):
        d = [np.nanmean(np.linalg.norm(x.x - skel.xyz_m[k], axis=1)) for x in tr.tracks]
        out[k] = tr.tracks[int(np.argmin(d))].track_id
    return out


def _crossing(t: float) -> np.ndarray:
    a = posed_body(t, np.array([-1.5, -0.2]), np.array([1.0, 0.2]))
    b = posed_body(t, np.array([1.5, -0.2]), np.array([-1.0, 0.2]))
    return np.stack([a, b])


def test_ids_survive_a_crossing() -> None:
    rng = np.random.default_rng(0)
    tr = Tracker(min_hits_to_publish=1)
    first = None
    for f in range(90):
        ids = _step(tr, _crossing(f / 30), f / 30, rng)
        first = first or ids
        assert ids == first, f
    assert len(tr.tracks) == 2


def test_ids_survive_a_half_second_gap_and_die_after_one_second() -> None:
    rng = np.random.default_rng(1)
    tr = Tracker(min_hits_to_publish=1)
    for f in range(30):
        ids = _step(tr, _crossing(f / 30), f / 30, rng)
    # 0.5 s without any observation, then both reappear where they walked to
    for f in range(30, 45):
        empty = _skel(np.zeros((0, N_BODY, 3)), rng)
        tr.update(f / 30, np.zeros(0, np.int64), empty, empty.xyz_m, np.zeros((0, N_BODY)))
    assert len(tr.tracks) == 2
    assert ids == _step(tr, _crossing(45 / 30), 45 / 30, rng)
    assert len(tr.published(45 / 30, 0.3)) == 2
    # now only person 0 keeps being seen: person 1's track dies once 1.0 s has passed
    for f in range(46, 46 + 40):
        t = f / 30
        keep = _step(tr, _crossing(t)[:1], t, rng)
        alive = {x.track_id for x in tr.tracks}
        if t - 45 / 30 <= 1.0:
            assert ids[1] in alive, t
        else:
            assert ids[1] not in alive, t
        assert keep[0] == ids[0]


def test_kf_predicts_constant_velocity_motion() -> None:
    rng = np.random.default_rng(2)
    tr = Tracker(min_hits_to_publish=1)
    v = np.array([1.0, 0.5, 0.0])
    base = np.zeros((1, N_BODY, 3)) + np.arange(N_BODY)[None, :, None] * 0.05
    for f in range(20):
        _step(tr, base + v * f / 30, f / 30, rng, noise_m=0.002)
    x, cov = tr.predict(20 / 30 + 0.1)
    err = np.linalg.norm(x[0] - (base[0] + v * (20 / 30 + 0.1)), axis=1)
    # 2 mm position noise leaves ~0.07 m/s velocity noise per axis: ~1.5 cm over the 0.13 s horizon
    assert np.median(err) < 0.03
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)


def test_duplicates_merge_and_tentative_tracks_are_not_published() -> None:
    rng = np.random.default_rng(3)
    tr = Tracker(min_hits_to_publish=3)
    body = _crossing(0.0)[:1]
    _step(tr, body, 0.0, rng)
    assert tr.published(0.0, 0.3) == []
    # a second detection of the same person (e.g. a split cluster) must not leave two tracks
    skel = _skel(np.concatenate([body, body + 0.05]), rng)
    tr.update(1 / 30, tr.assign(skel.xyz_m, 1 / 30), skel, skel.xyz_m, np.full((2, N_BODY), 0.9))
    assert len(tr.tracks) == 1
    _step(tr, body, 2 / 30, rng)
    assert len(tr.published(2 / 30, 0.3)) == 1


def test_batched_transitions_equal_the_single_ones() -> None:
    dt = np.array([0.0, 1 / 30, 0.1, -0.02])
    F, Q = cv_transitions(dt, 4.0)
    for i, d in enumerate(dt):
        f, q = cv_transition(float(d), 4.0)
        np.testing.assert_allclose(F[i], f, atol=1e-15)
        np.testing.assert_allclose(Q[i], q, atol=1e-15)


def test_position_prediction_equals_the_full_prediction() -> None:
    rng = np.random.default_rng(7)
    for model in ("kf", "ma3"):
        tr = Tracker(velocity_model=model)
        for k in range(4):
            _step(tr, _crossing(0.1 * k), 0.1 * k, rng)
        tr.tracks[0].time_s -= 0.05  # tracks last updated at different times
        x, _ = tr.predict(0.47)
        assert len(tr.tracks) == 2 and np.isfinite(x).all()
        np.testing.assert_array_equal(tr.predict_positions(tr.tracks, 0.47), x)
        assert tr.predict_positions([], 0.47).shape == (0, N_BODY, 3)


def test_kf_step_follows_the_kalman_equations_per_joint() -> None:
    from server.fusion.track import kf_step

    rng = np.random.default_rng(11)
    n, J = 2, N_BODY
    x_old = rng.normal(size=(n, J, 3))
    x_old[0, 3] = np.nan  # never seen: initialised from the skeleton
    x_old[1, 5] = np.nan  # never seen and not estimated: stays unknown
    v_old = rng.normal(0.0, 0.5, (n, J, 3))
    A = rng.normal(0.0, 0.05, (n, J, 6, 6))
    P_old = A @ np.swapaxes(A, -1, -2) + 1e-4 * np.eye(6)
    dt = np.array([0.04, 0.12])
    z = x_old + rng.normal(0.0, 0.02, (n, J, 3))
    z[0, 3] = [0.1, 0.2, 0.3]
    B = rng.normal(0.0, 0.02, (n, J, 3, 3))
    R = B @ np.swapaxes(B, -1, -2) + 1e-5 * np.eye(3)
    est = np.ones((n, J), bool)
    est[1, 5] = est[1, 6] = False
    meas = est.copy()
    meas[0, 7] = False  # estimated by the bones only
    x, P = kf_step(x_old, v_old, P_old, dt, z, R, meas, est, 4.0, 1.0)
    for i in range(n):
        F, Q = cv_transition(float(dt[i]), 4.0)
        known = np.isfinite(x_old[i, :, 0])
        for j in range(J):
            xp = F @ np.concatenate([x_old[i, j], v_old[i, j]])
            Pp = F @ P_old[i, j] @ F.T + Q
            if (i, j) == (0, 7):  # skeleton position and covariance, prediction's velocity block
                np.testing.assert_allclose(x[i, j], np.r_[z[i, j], xp[3:]], rtol=1e-12)
                np.testing.assert_allclose(P[i, j, :3, :3], R[i, j], rtol=1e-12)
                np.testing.assert_array_equal(P[i, j, :3, 3:], 0.0)
                np.testing.assert_allclose(P[i, j, 3:, 3:], Pp[3:, 3:], rtol=1e-12)
            elif (i, j) == (0, 3):  # fresh: mean velocity of the known joints
                v_mean = np.mean([x[i, k, 3:] for k in range(J) if known[k]], axis=0)
                np.testing.assert_allclose(x[i, j], np.r_[z[i, j], v_mean], rtol=1e-12)
                np.testing.assert_allclose(P[i, j], np.block([[R[i, j], np.zeros((3, 3))],
                                                              [np.zeros((3, 3)), np.eye(3)]]), rtol=1e-12)
            elif not est[i, j]:  # prediction only
                np.testing.assert_allclose(x[i, j], xp, rtol=1e-12)
                np.testing.assert_allclose(P[i, j], Pp, rtol=1e-12)
            else:
                H = np.eye(3, 6)
                K = Pp @ H.T @ np.linalg.inv(H @ Pp @ H.T + R[i, j])
                np.testing.assert_allclose(x[i, j], xp + K @ (z[i, j] - xp[:3]), rtol=1e-10, atol=1e-12)
                np.testing.assert_allclose(P[i, j], (np.eye(6) - K @ H) @ Pp, rtol=1e-9, atol=1e-12)


def test_kf_prediction_is_the_position_block_of_the_transition() -> None:
    rng = np.random.default_rng(9)
    tr = Tracker()
    for k in range(3):
        _step(tr, _crossing(0.1 * k), 0.1 * k, rng)
    tr.tracks[1].time_s -= 0.03
    times = np.array([0.2, 0.25, 0.4, 0.1])  # the last one before the tracks' time: backwards
    x, cov = tr.predict_tracks(tr.tracks, times)
    assert x.shape == (4, 2, N_BODY, 3) and cov.shape == (4, 2, N_BODY, 3, 3)
    for m, t in enumerate(times):
        for i, track in enumerate(tr.tracks):
            dt = t - track.time_s
            F, Q = cv_transition(abs(dt), tr.accel_psd)
            F[:3, 3:] = dt * np.eye(3)
            for j in range(N_BODY):
                Pp = F @ track.P[j] @ F.T + Q
                np.testing.assert_allclose(cov[m, i, j], Pp[:3, :3], rtol=1e-12, atol=1e-15)
                np.testing.assert_allclose(x[m, i, j], track.x[j] + dt * track.v[j], rtol=1e-15)
