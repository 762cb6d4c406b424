"""A started CalibrationRun solves in a child process: state() answers during a solve, a dead
child fails the run, and the child's result is the in-process one."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time
from collections.abc import Callable
from functools import partial

import numpy as np
import pytest
from gated import FailingBundleEngine, GatedEngine, HangingBundleEngine, StubbornHangingBundleEngine
from shared_data import lab_world
from synthetic import perfect_frameset

from api.rest import CalibrationRunState
from edge_client.sim import World
from server.calibration.config import CalibrationSettings
from server.calibration.process import CONTEXT
from server.calibration.run import SOLVING_AFTER_S, CalibrationRun, RunNotReadyError, StoredRun
from server.store.runs import RunRecord
from smartedge.bench.calib import perturb

RATE_HZ = 5.0
CAMERAS = ("cam_8", "cam_19", "cam_15", "cam_3", "cam_13")
WAIT_S = 60.0  # only against hanging: a spawned child imports numpy and GTSAM first


@pytest.fixture(scope="module")
def world() -> World:
    return lab_world(2, 3)


def _args(world: World) -> tuple[dict, dict, CalibrationSettings, str]:
    T0 = perturb({c: world.cameras[c].T_world_camera for c in CAMERAS}, CAMERAS[0], 0.05, 2.0,
                 np.random.default_rng(0))
    settings = CalibrationSettings(min_queued=30, hypotheses_per_cycle=30, seed=1)
    return {c: world.cameras[c].model for c in CAMERAS}, T0, settings, CAMERAS[0]


def _until(condition: Callable[[], bool]) -> bool:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _in_thread(call: Callable[[], object]) -> list[object]:
    """call() on another thread; [] if it did not return within WAIT_S (so a block fails, not hangs)."""
    out: list[object] = []
    t = threading.Thread(target=lambda: out.append(call()), daemon=True)
    t.start()
    t.join(WAIT_S)
    return out


def test_state_answers_while_the_child_is_inside_a_solve(world: World) -> None:
    busy, release = CONTEXT.Event(), CONTEXT.Event()
    run = CalibrationRun(1, *_args(world), engine_factory=partial(GatedEngine, busy=busy, release=release))
    run.start()
    try:
        run.on_frameset(perfect_frameset(world, CAMERAS, 0, RATE_HZ), {})
        assert busy.wait(WAIT_S), "the child never took the frameset"
        assert _until(lambda: run.child_pid is not None)
        assert run.child_pid != os.getpid()  # the engine is in another process
        answered = _in_thread(run.state)
        assert answered, "state() waited for the child's solve"
        state = answered[0]
        assert isinstance(state, CalibrationRunState)
        assert state.status == "running" and state.framesets_seen == 0
        revision = run.revision
        release.set()
        assert _until(lambda: run.state().framesets_seen == 1)
        assert run.revision > revision
    finally:
        release.set()
        run.close()


def test_a_long_step_of_the_child_shows_as_solving_and_moves_the_revision(world: World) -> None:
    busy, release = CONTEXT.Event(), CONTEXT.Event()
    run = CalibrationRun(1, *_args(world), engine_factory=partial(GatedEngine, busy=busy, release=release))
    run.start()
    try:
        assert run.state().solving_s is None
        run.on_frameset(perfect_frameset(world, CAMERAS, 0, RATE_HZ), {})
        assert busy.wait(WAIT_S), "the child never took the frameset"
        assert _until(lambda: run.state().solving_s is not None), "a held step never showed as solving"
        first = run.state().solving_s
        assert first is not None and first > SOLVING_AFTER_S
        revision = run.revision
        assert _until(lambda: run.revision > revision), "the progress stream would not hear of the solve"
        later = run.state().solving_s
        assert later is not None and later > first
        release.set()
        assert _until(lambda: run.state().framesets_seen == 1)
        assert run.state().solving_s is None
    finally:
        release.set()
        run.close()


def test_a_killed_child_fails_the_run_and_stop_returns(world: World) -> None:
    run = CalibrationRun(1, *_args(world))
    run.start()
    try:
        assert _until(lambda: run.child_pid is not None)
        os.kill(run.child_pid, signal.SIGKILL)
        assert _until(lambda: run.status == "failed"), run.state()
        state = run.state()
        assert state.status == "failed" and state.error is not None
        assert f"exit code {-signal.SIGKILL}" in state.error
        assert _in_thread(run.stop) == [None]  # no hang, and the failure stays
        assert run.state().status == "failed"
        run.on_frameset(perfect_frameset(world, CAMERAS, 0, RATE_HZ), {})  # ignored, no error
        with pytest.raises(RunNotReadyError):
            run.result_extrinsics()
    finally:
        run.close()


def test_the_child_computes_what_process_computes(world: World) -> None:
    framesets = [perfect_frameset(world, CAMERAS, f, RATE_HZ) for f in range(50)]
    local = CalibrationRun(1, *_args(world))
    for fs in framesets:
        local.process(fs)
    local.stop()
    live = CalibrationRun(1, *_args(world))
    live.start()
    try:
        for i, fs in enumerate(framesets):  # one at a time, so the inbox drops none
            live.on_frameset(fs, {})
            assert _until(lambda i=i: live.state().framesets_seen == i + 1)
        assert live.status == "running" and live.state().cycles == len(local.engine.cycles) > 0
        assert live.dropped_framesets == 0
        assert _in_thread(live.stop) == [None]
        assert live.status == "stopped"
        ours, bad = live.result_extrinsics()
        want, want_bad = local.result_extrinsics()
        assert bad == want_bad and ours.keys() == want.keys()
        for sid in ours:
            np.testing.assert_allclose(ours[sid].matrix(), want[sid].matrix(), atol=1e-9)
        assert live.state().model_dump(exclude={"cycle_s"}) == local.state().model_dump(exclude={"cycle_s"})
    finally:
        live.close()
    assert not live._child.is_alive()  # joined, no orphan


def test_a_frameset_that_cannot_be_sent_fails_the_run_and_ends_the_child(world: World) -> None:
    run = CalibrationRun(1, *_args(world))
    run.start()
    try:
        assert _until(lambda: run.child_pid is not None)
        unpicklable = perfect_frameset(world, CAMERAS, 0, RATE_HZ)
        object.__setattr__(unpicklable, "views", {"cam_8": lambda: None})
        run.on_frameset(unpicklable, {})
        assert _until(lambda: run.status == "failed"), run.state()
        assert (run.error or "").startswith("forwarding to the calibration process failed")
        assert _until(lambda: not run._child.is_alive())  # it saw its pipe close
    finally:
        run.close()


def test_a_failing_final_bundle_adjustment_keeps_the_run_and_its_estimate(world: World) -> None:
    models, T0, settings, reference = _args(world)
    run = CalibrationRun(1, models, T0, dataclasses.replace(settings, duration_s=2.0), reference,
                         engine_factory=FailingBundleEngine)
    for k in range(int(3 * RATE_HZ)):
        run.process(perfect_frameset(world, CAMERAS, k, RATE_HZ))
    state = run.state()
    assert state.status == "finished"  # not "failed": the online estimate stands
    assert state.error is not None and "bundle adjustment failed" in state.error


@pytest.mark.parametrize("engine", [HangingBundleEngine, StubbornHangingBundleEngine])
def test_a_run_that_ends_itself_and_hangs_in_its_end_solve_stops_with_the_online_estimate(
    world: World, engine: type,
) -> None:
    """A run that reaches its duration runs its end solve on that frameset in the child; if the child never
    answers, the run does not stay "running" for good: after the answer timeout it is stopped, its child
    killed (SIGKILL when it ignores SIGTERM), and its last online estimate can still be applied."""
    cameras, T0, settings, ref = _args(world)
    settings = dataclasses.replace(settings, duration_s=10.0)  # reached by frame 50 at 5 Hz
    records: list[RunRecord] = []
    # 10 s: far above a cycle's answer on a loaded machine (these runs are too short for a periodic solve;
    # the child's start, its imports, does not count)
    run = CalibrationRun(1, cameras, T0, settings, ref, engine_factory=engine,
                         persist=records.append, answer_timeout_s=10.0)
    run.start()
    try:
        assert _until(lambda: run.child_pid is not None)
        for i in range(50):
            run.on_frameset(perfect_frameset(world, CAMERAS, i, RATE_HZ), {})
            assert _until(lambda i=i: run.state().framesets_seen == i + 1)
        assert run.state().cycles > 0 and run.status == "running"
        online, _ = run.result_extrinsics()
        run.on_frameset(perfect_frameset(world, CAMERAS, 50, RATE_HZ), {})  # the duration: the end solve hangs
        assert run._ended.wait(WAIT_S)  # the forwarder ended the run (and stored its last record)
        state = run.state()
        assert state.status == "stopped", state
        assert "did not answer within 10 s" in (state.error or "") and "online estimate" in (state.error or "")
        assert _until(lambda: not run._child.is_alive())  # killed, not left solving
        after, _ = run.result_extrinsics()
        assert after.keys() == online.keys()
        for sid in after:
            np.testing.assert_allclose(after[sid].matrix(), online[sid].matrix(), atol=1e-12)
        stored = StoredRun(records[-1])  # a restarted server can still apply it
        assert stored.status == "stopped" and stored.error == state.error
    finally:
        run.close()


def test_close_kills_a_child_that_ignores_sigterm(world: World) -> None:
    """Server shutdown ends the run's child even when SIGTERM does not: SIGKILL follows."""
    run = CalibrationRun(1, *_args(world), engine_factory=StubbornHangingBundleEngine)
    run.start()
    try:
        assert _until(lambda: run.child_pid is not None)  # the child built its engine: SIGTERM is ignored
        run.on_frameset(perfect_frameset(world, CAMERAS, 0, RATE_HZ), {})
        assert _until(lambda: run.state().framesets_seen == 1)
    finally:
        run.close()
    assert not run._child.is_alive()
    assert run.status == "stopped" and "shut down" in (run.state().error or "")


def test_a_final_bundle_adjustment_past_the_timeout_leaves_the_online_estimate(world: World) -> None:
    records: list[RunRecord] = []
    run = CalibrationRun(1, *_args(world), engine_factory=HangingBundleEngine, persist=records.append)
    run.start()
    try:
        for i in range(50):
            run.on_frameset(perfect_frameset(world, CAMERAS, i, RATE_HZ), {})
            assert _until(lambda i=i: run.state().framesets_seen == i + 1)
        assert run.state().cycles > 0
        online, _ = run.result_extrinsics()
        assert _in_thread(lambda: run.stop(timeout_s=1.0)) == [None]
        state = run.state()
        assert state.status == "stopped", state
        assert "did not end within 1 s" in (state.error or "") and "online estimate" in (state.error or "")
        assert _until(lambda: not run._child.is_alive())  # killed, not left solving
        after, _ = run.result_extrinsics()  # the online estimate, still applicable
        assert after.keys() == online.keys()
        for sid in after:
            np.testing.assert_allclose(after[sid].matrix(), online[sid].matrix(), atol=1e-12)
        stored = StoredRun(records[-1])  # what a restarted server reads back: still applicable
        assert stored.status == "stopped" and stored.error == state.error
        again, _ = stored.result_extrinsics()
        for sid in after:
            np.testing.assert_allclose(again[sid].matrix(), online[sid].matrix(), atol=1e-12)
    finally:
        run.close()
