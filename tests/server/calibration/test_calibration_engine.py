from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from shared_data import lab_world
from synthetic import perfect_frameset

from edge_client.sim import World
from server.calibration.config import CalibrationSettings
from server.calibration.coverage import LOW_COVERAGE
from server.calibration.engine import MAX_FRAMESET_GAP_S, CalibrationEngine, solves_agree, watched_step_s
from server.calibration.filter import filter_frameset
from server.calibration.refine import rigid_alignment_errors
from server.calibration.run import CalibrationRun
from server.fusion.types import Frameset
from smartedge.bench.calib import perturb

RATE_HZ = 5.0


@pytest.fixture(scope="module")
def world() -> World:
    return lab_world(2, 3)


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


def _still_rig(moved_m: float = 0.0, moved_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Four camera poses and the same with camera 2 moved moved_m along x and turned moved_deg about z."""
    T = np.broadcast_to(np.eye(4), (4, 4, 4)).copy()
    T[:, :3, 3] = [[0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0]]
    T2 = T.copy()
    a = np.radians(moved_deg)
    T2[2, :3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T2[2, 0, 3] += moved_m
    return T, T2


def test_two_solves_agree_only_when_every_camera_is_solved_still_and_sure() -> None:
    s = CalibrationSettings()  # 0.03 m / 0.3° between the solves, σ under 0.03 m / 0.3°
    solved = np.ones(4, dtype=bool)
    sig_m, sig_deg = np.array([1e-6, 0.01, 0.02, 0.01]), np.array([1e-6, 0.1, 0.2, 0.1])
    T, T2 = _still_rig(0.02, 0.2)
    assert solves_agree(T, T2, solved, sig_m, sig_deg, 0, s)
    # A camera nobody walked past is not in the solves: it does not move, but it is not settled.
    assert not solves_agree(T, T, np.array([True, True, True, False]), sig_m, sig_deg, 0, s)
    assert solves_agree(T, T, np.array([False, True, True, True]), sig_m, sig_deg, 0, s)  # the gauge
    assert not solves_agree(*_still_rig(0.04, 0.0), solved, sig_m, sig_deg, 0, s)
    assert not solves_agree(*_still_rig(0.0, 0.4), solved, sig_m, sig_deg, 0, s)
    assert not solves_agree(T, T2, solved, sig_m + [0, 0.03, 0, 0], sig_deg, 0, s)  # still, but loose
    assert not solves_agree(T, T2, solved, sig_m, sig_deg + [0, 0, 0, 0.3], 0, s)
    assert solves_agree(T, T2, solved, sig_m + [1.0, 0, 0, 0], sig_deg, 0, s)  # the reference's σ: none


# The test rig: the cameras of the 2-person lab (seed 3) that see people in its first 12 s (cam_11 the
# reference); the 6 of the 20 that see nobody then are the unmeasured ones.
SEEN = ("cam_11", "cam_12", "cam_13", "cam_15", "cam_19", "cam_3", "cam_5", "cam_8", "cam_9")
QUICK = dict(min_queued=10, hypotheses_per_cycle=10, bundle_every_s=4.0, bundle_next_s=2.0, bundle_min_factors=50)


def _fed_engine(world: World, cameras: Sequence[str], streaming: Sequence[str], seconds: float,
                **settings: float) -> CalibrationEngine:
    """An engine over `cameras` from a 0.05 m / 2° guess, fed exact keypoints of the `streaming` ones."""
    T = {c: world.cameras[c].T_world_camera for c in cameras}
    T0 = perturb(T, "cam_11", 0.05, 2.0, np.random.default_rng(0))
    engine = CalibrationEngine({c: world.cameras[c].model for c in cameras}, T0,
                               CalibrationSettings(**{**QUICK, **settings}), "cam_11")
    for f in range(int(seconds * RATE_HZ)):
        engine.add_frameset(perfect_frameset(world, streaming, f, RATE_HZ))
        if engine.converged_at_s is not None:
            break
    return engine


def test_a_settled_run_converges_at_a_periodic_solve_counted_from_time_zero(world: World) -> None:
    engine = _fed_engine(world, SEEN, SEEN, 12.0)
    assert engine.converged_at_s is not None
    periodic = [b for b in engine.bundles if not b.final]
    assert len(periodic) >= 2 and periodic[-1].solved == len(SEEN)
    assert engine.converged_at_s == pytest.approx(periodic[-1].time_s) and engine.converged_at_s > 0
    assert periodic[-1].since_previous_m < 0.03 and periodic[-1].since_previous_deg < 0.3


def test_convergence_waits_for_every_camera_to_be_measured(world: World) -> None:
    """The same data with six more cameras that see nobody (bounds as wide as a room): those do not
    move between the solves either, but no solve has solved them."""
    ids = sorted(world.cameras)
    engine = _fed_engine(world, ids, ids, 12.0, converged_m=10.0, converged_deg=90.0, converged_sigma_m=10.0,
                         converged_sigma_deg=90.0)
    periodic = [b for b in engine.bundles if not b.final]
    assert len(periodic) >= 3
    assert all(b.solved <= len(ids) - 6 for b in periodic)
    assert engine.converged_at_s is None


def test_an_auto_stopped_run_ends_converged_with_the_end_solve(world: World) -> None:
    T = {c: world.cameras[c].T_world_camera for c in SEEN}
    T0 = perturb(T, "cam_11", 0.05, 2.0, np.random.default_rng(0))
    run = CalibrationRun(1, {c: world.cameras[c].model for c in SEEN}, T0,
                         CalibrationSettings(**QUICK, auto_stop=True), "cam_11")
    frames = int(12 * RATE_HZ)
    for f in range(frames):
        run.process(perfect_frameset(world, SEEN, f, RATE_HZ))
    state = run.state()
    assert state.status == "converged" and state.converged
    assert state.converged_after_s == run.engine.converged_at_s
    assert run.engine.bundles[-1].final  # the result is the end solve over the archive
    assert run.engine.bundles[-1].time_s < (frames - 1) / RATE_HZ  # and nothing was taken after it
    assert state.framesets_seen < frames


def test_watched_time_caps_gaps_in_the_stream() -> None:
    assert watched_step_s(0.2) == 0.2 and watched_step_s(1.2) == 1.2  # a live child's gaps (its cycles)
    assert watched_step_s(30.0) == MAX_FRAMESET_GAP_S  # a solve or a pause
    assert watched_step_s(-0.2) == 0.0


def test_a_gap_in_the_stream_does_not_bring_the_next_periodic_solve_forward(world: World) -> None:
    """A live run's child takes no framesets while it solves: 10 s missing after 5 s of frames. The next
    periodic solve still follows bundle_next_s of watched time (the gap counting MAX_FRAMESET_GAP_S), not
    the first cycle after the gap (which would solve over the same archive and agree with the last solve
    by construction)."""
    T = {c: world.cameras[c].T_world_camera for c in SEEN}
    T0 = perturb(T, "cam_11", 0.05, 2.0, np.random.default_rng(0))
    settings = CalibrationSettings(**{**QUICK, "bundle_next_s": 3 * MAX_FRAMESET_GAP_S})
    engine = CalibrationEngine({c: world.cameras[c].model for c in SEEN}, T0, settings, "cam_11")
    before, after = range(int(5 * RATE_HZ)), range(int(15 * RATE_HZ), int(25 * RATE_HZ))
    for f in [*before, *after]:
        engine.add_frameset(perfect_frameset(world, SEEN, f, RATE_HZ))
    times = [b.time_s for b in engine.bundles if not b.final]
    last_before_s, first_after_s = (before[-1] - before[0]) / RATE_HZ, after[0] / RATE_HZ
    assert len(times) >= 2 and times[0] <= last_before_s < first_after_s < times[1]
    framesets_between_s = (last_before_s - times[0]) + (times[1] - first_after_s)
    assert framesets_between_s >= settings.bundle_next_s - MAX_FRAMESET_GAP_S - 1e-9
    assert times[1] > first_after_s + settings.cycle_period_s


def test_a_repeated_frameset_is_archived_once(world: World) -> None:
    """A stream that repeats its framesets (a replay, a sensor resending its frames) at later times: a
    frameset archived twice would weigh double in every solve. Four passes of 4 s archive each distinct
    frameset exactly once (at 5 Hz a cycle's 2–3 new framesets are all archived)."""
    T = {c: world.cameras[c].T_world_camera for c in SEEN}
    T0 = perturb(T, "cam_11", 0.05, 2.0, np.random.default_rng(0))
    engine = CalibrationEngine({c: world.cameras[c].model for c in SEEN}, T0,
                               CalibrationSettings(**{**QUICK, "bundle_every_s": None}), "cam_11")
    frames = [perfect_frameset(world, SEEN, f, RATE_HZ) for f in range(int(4 * RATE_HZ))]
    distinct = {d.content_key() for fs in frames
                if (d := filter_frameset(fs, engine.cameras, engine.index, engine.settings)) is not None}
    span_s = len(frames) / RATE_HZ
    for k in range(4):
        for fs in frames:
            engine.add_frameset(Frameset(fs.frameset_id + 1000 * k, fs.capture_time_s + k * span_s, fs.views))
        if k == 0:
            after_first = len(engine.frame_archive)
    keys = [det.content_key() for det in engine.frame_archive]
    assert len(distinct) == len(frames) and after_first > 0
    assert len(keys) == len(distinct) and set(keys) == distinct


def test_an_archive_of_no_frames_solves_over_the_sampled_hypotheses(world: World) -> None:
    """archive_frames_len = 0 (config: the sampled hypotheses instead of re-associated frames): the
    engine keeps no frame and its solves still run, over the hypotheses archived as they arrived."""
    engine = _fed_engine(world, SEEN, SEEN, 6.0, archive_frames_len=0)
    assert len(engine.frame_archive) == 0 and not engine._archived_keys
    assert [b for b in engine.bundles if not b.final] and len(engine.archive.items()) > 0


def test_the_run_state_tells_how_much_of_each_image_its_people_covered(world: World) -> None:
    """Cameras that see people report the share of their image the keypoints fell in (and advice when it
    is small); those that see nobody report none, and their reason says why."""
    ids = sorted(world.cameras)
    T = {c: world.cameras[c].T_world_camera for c in ids}
    run = CalibrationRun(1, {c: world.cameras[c].model for c in ids}, perturb(T, "cam_11", 0.05, 2.0,
                         np.random.default_rng(0)), CalibrationSettings(**QUICK), "cam_11")
    for f in range(int(3 * RATE_HZ)):
        run.process(perfect_frameset(world, ids, f, RATE_HZ))
    cameras = {c.sensor_id: c for c in run.state().cameras}
    share = dict(zip(run.engine.camera_ids, run.engine.image_coverage(), strict=True))
    seen = [c for c in ids if np.isfinite(share[c])]
    assert set(SEEN) <= set(seen) and len(seen) < len(ids)
    for c in ids:
        state = cameras[c]
        if c in seen:
            assert state.image_coverage == pytest.approx(share[c]) and 0 < state.image_coverage <= 1
            fitted = state.constrained and c != run.engine.reference_camera  # the reference's pose is given
            assert (state.advice is not None) == (fitted and state.image_coverage < LOW_COVERAGE)
        else:
            assert state.image_coverage is None and state.advice is None and state.reason
