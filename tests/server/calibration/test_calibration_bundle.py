from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from shared_data import lab_world
from synthetic import perfect_frameset

from edge_client.sim import World
from server.calibration.bundle import (
    BUNDLE_MIN_CONFIDENCE,
    bundle_adjust,
    gated_observations,
    kernel_width,
    outlier_views,
    without_views,
)
from server.calibration.checks import SolveSupport
from server.calibration.config import CalibrationSettings
from server.calibration.engine import CalibrationEngine
from server.calibration.refine import rigid_alignment_errors, umeyama
from smartedge.bench.calib import perturb

RATE_HZ = 5.0


@pytest.fixture(scope="module")
def world() -> World:
    return lab_world(2, 3)


@pytest.fixture(scope="module")
def archive_engine(world: World) -> tuple[CalibrationEngine, np.ndarray, np.ndarray]:
    """An engine fed 40 s of exact keypoints from a 0.10 m / 4° guess, no bundle adjustment yet."""
    ids = sorted(world.cameras)
    T_true = {c: world.cameras[c].T_world_camera for c in ids}
    T0 = perturb(T_true, ids[0], 0.10, 4.0, np.random.default_rng(0))
    settings = CalibrationSettings(min_queued=30, hypotheses_per_cycle=30, seed=1, bundle_every_s=None,
                                   bundle_at_end=True)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T0, settings, ids[0])
    for f in range(int(40 * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, ids, f, RATE_HZ))
    truth = np.stack([T_true[c] for c in engine.camera_ids])
    return engine, truth, np.stack([T0[c] for c in engine.camera_ids])


def shape_error_m(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """Mean camera-centre error (m) after the similarity (with scale) alignment onto the truth."""
    s, R, t = umeyama(T_est[:, :3, 3], T_true[:, :3, 3], with_scale=True)
    return float(np.linalg.norm(s * T_est[:, :3, 3] @ R.T + t - T_true[:, :3, 3], axis=-1).mean())


def test_outlier_views_are_those_far_above_the_median() -> None:
    px = np.array([[1.0, 2.0, np.nan], [1.5, 40.0, 2.0]])
    assert outlier_views(px, 4.0, 8.0).tolist() == [[False, False, False], [False, True, False]]
    assert not outlier_views(np.array([1.0, 6.0]), 4.0, 8.0).any()  # under the pixel floor


def test_the_kernel_width_is_capped_in_units_of_the_actual_scatter() -> None:
    # Claimed σ 4.5× the actual (variance factor 1/4.5²): 5 actual σ are 5/4.5 claimed σ, under robust_k.
    assert kernel_width(2.0, 1.0 / 4.5**2, 5.0) == pytest.approx(5.0 / 4.5)
    # Claimed σ only 2× too wide: 5 actual σ are 2.5 claimed σ, wider than robust_k, which stays.
    assert kernel_width(2.0, 0.25, 5.0) == 2.0
    assert kernel_width(2.0, float("nan"), 5.0) == 2.0 and kernel_width(2.0, 0.0, 5.0) == 2.0


def test_final_bundle_adjustment_recovers_the_shape_from_exact_keypoints(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    engine, truth, _ = archive_engine
    seen = np.array([c not in engine.unconstrained() for c in engine.camera_ids])
    T_online = engine.T_world_camera[seen]
    _, rot_online = rigid_alignment_errors(T_online, truth[seen])  # unseen cameras would tilt the alignment
    stats = engine.finish()
    assert stats is not None and stats.final and stats.hypotheses >= 50
    assert engine.finish() is None  # once
    # Nothing to resect after it on a rig the data reach: its rounds ran once.
    assert not engine.resections and sum(b.final for b in engine.bundles) == engine.settings.bundle_rounds
    # The filters restart from the solve's marginals, not from its weak pose prior (1 m / 30°).
    sig_m, sig_deg = engine.sigma()
    assert sig_m[seen].max() < 0.1 and sig_deg[seen].max() < 3.0
    T_final = engine.T_world_camera[seen]
    pos, rot = rigid_alignment_errors(T_final, truth[seen])
    assert stats.reproj_px_after < 0.5
    # The shape becomes exact (error after a similarity alignment) ...
    assert shape_error_m(T_final, truth[seen]) < 0.25 * shape_error_m(T_online, truth[seen])
    assert shape_error_m(T_final, truth[seen]) < 0.003
    assert rot.mean() < 0.05 and rot.mean() < 0.5 * rot_online.mean()
    # ... and the rigid error is what the scale taken from the 0.10 m guess leaves (≈ 1 cm here).
    assert pos.mean() < 0.02


def _first_view_shifted(hyps: list, chosen: set[int], offset_xn: np.ndarray) -> list:
    """The hypotheses with the first view's keypoints of the chosen ones moved by offset_xn
    (normalised units; (2,) for all joints or (17, 2) per joint); the others are the same objects."""
    return [replace(h, xn=h.xn + offset_xn * (np.arange(len(h.camera)) == 0)[:, None, None])
            if i in chosen else h for i, h in enumerate(hyps)]


def _seen_errors(res, truth: np.ndarray) -> tuple[float, float]:
    """Mean position (m) and rotation (°) error, after rigid alignment, of the cameras the solve saw."""
    pos, rot = rigid_alignment_errors(res.solve.T_world_camera, truth)
    seen = res.solve.n_obs > 0
    return float(pos[seen].mean()), float(rot[seen].mean())

def test_bundle_adjustment_drops_views_of_another_person(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    engine, truth, _ = archive_engine
    hyps = engine.archive.items()[:200]
    assert len(hyps) >= 100
    rng = np.random.default_rng(5)
    bad = set(rng.choice(len(hyps), 15, replace=False).tolist())
    # In each of these, one view's person is 0.15 normalised units away (≈ 100+ px): a mixed association.
    mixed = _first_view_shifted(hyps, bad, np.array([0.15, 0.0]))
    res = bundle_adjust(mixed, truth, engine.ref_index, engine.focal_px, robust_k=2.0)
    assert res.views_dropped >= 15
    pos, rot = _seen_errors(res, truth)
    assert pos < 0.01 and rot < 0.1


def test_bundle_adjustment_gates_single_keypoints_far_off_and_keeps_their_views(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    engine, truth, _ = archive_engine
    hyps = engine.archive.items()[:200]
    rng = np.random.default_rng(6)
    bad = set(rng.choice(len(hyps), 20, replace=False).tolist())
    # One wrist of the first view 0.05 normalised units (tens of px) off: a limb given to the wrong
    # person; the view's other joints are exact, so its median (the view gate) does not see it.
    wrist = np.zeros((17, 2))
    wrist[9] = [0.05, 0.0]
    moved = _first_view_shifted(hyps, {i for i in bad if hyps[i].conf[0, 9] > 0}, wrist)
    n_moved = sum(m is not h for m, h in zip(moved, hyps, strict=True))
    assert n_moved >= 10
    res = bundle_adjust(moved, truth, engine.ref_index, engine.focal_px, robust_k=2.0)
    assert res.observations_gated >= n_moved
    assert res.views_dropped == 0
    pos, rot = _seen_errors(res, truth)
    assert pos < 0.005 and rot < 0.05


def test_gated_observations_need_both_the_sigma_and_the_pixel_bound(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    engine, truth, _ = archive_engine
    hyps = engine.archive.items()[:60]
    res = bundle_adjust(hyps, truth, engine.ref_index, engine.focal_px, robust_k=2.0, rounds=1).solve
    # Exact keypoints: the actual scatter is rounding noise, so σ alone would gate about 1 % of them.
    assert not gated_observations(res, hyps, engine.focal_px, 3.0, 4.0).any()
    assert gated_observations(res, hyps, engine.focal_px, 3.0, 0.0).any()


def test_a_view_less_hypothesis_keeps_at_least_two_views(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    h = next(h for h in archive_engine[0].archive.items() if len(h.camera) >= 3)
    drop = np.zeros(len(h.camera), dtype=bool)
    drop[0] = True
    kept = without_views(h, drop)
    assert kept is not None and kept.camera.tolist() == h.camera[1:].tolist() and kept.xn.shape[0] == len(h.camera) - 1
    drop[:] = True
    drop[0] = False
    assert without_views(h, drop) is None



def test_the_final_solve_reassociates_the_archived_frames(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    engine, truth, T0 = archive_engine
    assert len(engine.frame_archive) >= 50
    under_truth = engine.reassociated(truth)
    assert len(under_truth) >= len(engine.frame_archive)  # every archived frame gave a hypothesis
    assert not any(h.mixed for h in under_truth)
    # The same frames, associated under another estimate, give other hypotheses (centres from it).
    other = engine.reassociated(T0)
    assert not np.allclose(np.stack([h.centre_world_m for h in under_truth[:20]]),
                           np.stack([h.centre_world_m for h in other[:20]]))


def test_keypoints_under_the_bundle_confidence_have_no_factor(
    archive_engine: tuple[CalibrationEngine, np.ndarray, np.ndarray],
) -> None:
    engine, truth, _ = archive_engine
    hyps = engine.archive.items()[:100]
    base = bundle_adjust(hyps, truth, engine.ref_index, engine.focal_px, robust_k=2.0, rounds=1)
    # The first view's wrist of every hypothesis scored under the threshold and 0.05 units (tens of px)
    # off: one round (no gate between rounds), so only the confidence keeps them out.
    wrist = np.zeros((17, 2))
    wrist[9] = [0.05, 0.0]
    first = [np.arange(len(h.camera))[:, None] == 0 for h in hyps]
    low = [replace(m, conf=np.where(f & (np.arange(17) == 9) & (m.conf > 0), BUNDLE_MIN_CONFIDENCE - 0.05, m.conf))
           for m, f in zip(_first_view_shifted(hyps, set(range(len(hyps))), wrist), first, strict=True)]
    n_low = sum(int(base.solve.used[i, h.camera[0], 9]) for i, h in enumerate(hyps))
    assert n_low >= 20
    res = bundle_adjust(low, truth, engine.ref_index, engine.focal_px, robust_k=2.0, rounds=1)
    assert base.solve.n_obs.sum() - res.solve.n_obs.sum() >= n_low
    pos, rot = _seen_errors(res, truth)
    assert pos < 0.005 and rot < 0.05


def test_a_camera_the_end_solve_barely_sees_is_reported_and_not_applied(world: World) -> None:
    """One camera streams only its first 3 framesets (≤ 2 persons × 17 joints × 3 < bundle_min_factors):
    the end solve keeps it at the online estimate, so the run reports it and why instead of calling it
    calibrated; every camera the solve took stays constrained."""
    ids = sorted(world.cameras)
    T_true = {c: world.cameras[c].T_world_camera for c in ids}
    T0 = perturb(T_true, ids[0], 0.10, 4.0, np.random.default_rng(0))
    settings = CalibrationSettings(min_queued=30, hypotheses_per_cycle=30, seed=1, bundle_every_s=None)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T0, settings, ids[0])
    brief = next(c for c in ids[1:] if all(perfect_frameset(world, [c], f, RATE_HZ).views[c].percepts.persons
                                          for f in range(3)))
    for f in range(int(30 * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, ids if f < 3 else [c for c in ids if c != brief], f, RATE_HZ))
    before = engine.unconstrained()
    assert brief not in before  # the cycles' counts took it for constrained
    b = engine.index[brief]
    R_online = engine.T_world_camera[b, :3, :3].copy()
    assert engine.finish() is not None
    after = engine.unconstrained()
    factors = engine.solve_factors()
    assert factors is not None and 0 < factors[b] < settings.bundle_min_factors
    assert brief in after and f"{factors[b]} keypoint observations in the joint solve" in after[brief]
    assert "did not take its pose" in after[brief]
    # ... and it did not: its orientation is the online one (the scale match moves positions only).
    np.testing.assert_allclose(engine.T_world_camera[b, :3, :3], R_online, atol=1e-12)
    assert not engine.resections
    solved = set(ids) - set(after)
    assert len(solved) >= 10 and solved >= set(ids) - set(before) - {brief}
    assert all(factors[engine.index[c]] >= settings.bundle_min_factors for c in solved - {ids[0]})


def test_a_camera_resected_after_the_latest_solve_is_not_taken_for_solved(
    world: World, monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Resection moves a camera after a solve: until a solve takes it at its new pose, the run does not
    report it as calibrated by the solve before; the others stay as that solve left them."""
    import server.calibration.engine as engine_module

    ids = sorted(world.cameras)
    settings = CalibrationSettings(min_queued=10**6, seed=1)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids},
                               {c: world.cameras[c].T_world_camera for c in ids}, settings, ids[0])
    for f in range(3):
        engine.add_frameset(perfect_frameset(world, ids, f, RATE_HZ))
    C = len(ids)
    taken = np.arange(C) != engine.ref_index
    engine._last_support = SolveSupport(taken, np.full(C, 500), np.ones((C, C), dtype=bool),
                                        settings.bundle_min_factors)
    taken = [c for c in ids[1:] if c not in engine.unconstrained()]
    assert len(taken) >= 2
    moved = engine.index[taken[0]]
    T_moved = engine.T_world_camera[moved].copy()
    T_moved[:3, 3] += 0.3
    monkeypatch.setattr(engine_module, "resect_rig",
                        lambda *a, **k: [(moved, 5, SimpleNamespace(T_world_camera=T_moved, inliers=40))])
    out = engine.resect_cameras(0.0, [object()], np.zeros(1, dtype=np.int64), np.ones(C, dtype=bool))
    assert [r.camera_id for r in out] == [taken[0]]
    bad = engine.unconstrained()
    assert taken[0] in bad and "placed by resection after the latest joint solve" in bad[taken[0]]
    assert not set(taken[1:]) & set(bad)
