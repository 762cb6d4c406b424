from __future__ import annotations

import numpy as np
import pytest
from synthetic import perfect_frameset

from edge_client.sim import World
from server.calibration.config import CalibrationSettings
from server.calibration.engine import CalibrationEngine
from server.calibration.refine import rigid_alignment_errors
from smartedge.bench.calib import perturb

RATE_HZ = 5.0


@pytest.fixture(scope="module")
def world() -> World:
    return World("lab", 2, 3)


def test_noise_free_rig_converges_towards_the_truth(world: World) -> None:
    ids = sorted(world.cameras)
    T_true = {c: world.cameras[c].T_world_camera for c in ids}
    T0 = perturb(T_true, ids[0], 0.05, 2.0, np.random.default_rng(0))
    settings = CalibrationSettings(min_queued=30, hypotheses_per_cycle=30, seed=1)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T0, settings, ids[0])
    truth = np.stack([T_true[c] for c in engine.camera_ids])
    pos0, rot0 = rigid_alignment_errors(engine.T_world_camera, truth)
    for f in range(int(40 * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, ids, f, RATE_HZ))
    pos, rot = rigid_alignment_errors(engine.T_world_camera, truth)
    seen = np.array([c not in engine.unconstrained() for c in engine.camera_ids])
    assert len(engine.cycles) > 20
    assert seen.sum() >= 10
    assert engine.cycles[-1].reproj_px_after < 1.0  # exact keypoints: the fit becomes exact
    assert pos[seen].mean() < 0.5 * pos0[seen].mean()
    assert rot[seen].mean() < 0.5 * rot0[seen].mean()


def test_too_few_cameras_and_unknown_reference_are_refused(world: World) -> None:
    cam = world.cameras["cam_0"]
    with pytest.raises(ValueError, match="at least 2 cameras"):
        CalibrationEngine({"cam_0": cam.model}, {"cam_0": cam.T_world_camera})
    two = {c: world.cameras[c].model for c in ("cam_0", "cam_1")}
    with pytest.raises(ValueError, match="reference camera"):
        CalibrationEngine(two, {c: world.cameras[c].T_world_camera for c in two}, reference_camera="cam_9")


def test_cameras_without_people_are_reported_not_calibrated(world: World) -> None:
    ids = sorted(world.cameras)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids},
                               {c: world.cameras[c].T_world_camera for c in ids},
                               CalibrationSettings(min_queued=10**6), ids[0])
    for f in range(5):
        engine.add_frameset(perfect_frameset(world, ids[:3], f, RATE_HZ))  # only three cameras stream
    bad = engine.unconstrained()
    assert set(ids[3:]) <= set(bad)
    assert all(bad[c].startswith("no person seen") for c in ids[3:])


def test_convergence_time_counts_from_the_first_frameset_at_time_zero(world: World) -> None:
    ids = sorted(world.cameras)
    settings = CalibrationSettings(min_queued=10, hypotheses_per_cycle=10, min_cycles=3, converged_cycles=2,
                                   converged_m=1.0, converged_deg=90.0, converged_sigma_m=1.0,
                                   converged_sigma_deg=90.0)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids},
                               {c: world.cameras[c].T_world_camera for c in ids}, settings)
    for f in range(int(12 * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, ids, f, RATE_HZ))  # frame 0 is at t = 0 s
        if engine.converged_at_s is not None:
            break
    assert engine.converged_at_s is not None
    assert engine.converged_at_s == pytest.approx(engine.cycles[-1].time_s) and engine.converged_at_s > 0


def test_convergence_waits_for_every_camera_to_be_measured(world: World) -> None:
    """A camera nobody walked past does not move either: the movement window alone would call the
    run converged; the σ bound keeps it open while that camera's σ is still the initial one."""
    ids = sorted(world.cameras)
    T = {c: world.cameras[c].T_world_camera for c in ids}
    settings = CalibrationSettings(min_cycles=2, converged_cycles=2)
    engine = CalibrationEngine({c: world.cameras[c].model for c in ids}, T, settings, ids[0])
    truth = np.stack([T[c] for c in engine.camera_ids])
    engine._history = [truth.copy() for _ in range(3)]  # three cycles, nothing moved
    assert not engine._settled()  # every σ at the initial 0.025 m / 1°
    engine.P[:] = np.diag([np.radians(0.05) ** 2] * 3 + [0.003**2] * 3)
    assert engine._settled()
    engine.P[3] = np.diag([np.radians(0.5) ** 2] * 3 + [0.003**2] * 3)  # one camera still uncertain
    assert not engine._settled()
