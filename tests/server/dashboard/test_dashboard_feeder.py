"""The feeder throttles, coalesces to the newest state, never blocks the producer, and survives errors."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager

import pytest

from api.camera import CameraModel
from api.messages import Feedback, Percepts
from api.rest import SceneState
from server.dashboard import Dashboard, DashboardFeeder
from server.dashboard.synthetic import ring_cameras, walking_scene


class RecordingSink:
    def __init__(self, draw_s: float = 0.0, fail_on: set[int] | None = None) -> None:
        self.draw_s = draw_s
        self.fail_on = fail_on or set()
        self.frameset_ids: list[int] = []
        self.threads: set[str] = set()
        self.drawn = threading.Event()

    def update(
        self, cameras: Mapping[str, CameraModel], scene: SceneState, sensor_status: Mapping[str, str],
        percepts: Mapping[str, Percepts] | None = None, feedback: Mapping[str, Feedback] | None = None,
    ) -> None:
        self.percepts, self.feedback = percepts, feedback
        self.threads.add(threading.current_thread().name)
        time.sleep(self.draw_s)
        if scene.frameset_id in self.fail_on:
            raise RuntimeError(f"bad frameset {scene.frameset_id}")
        self.frameset_ids.append(scene.frameset_id)
        self.drawn.set()


def wait_until(predicate: Callable[[], object], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


@pytest.fixture
def cameras() -> dict[str, CameraModel]:
    return ring_cameras(3)


@contextmanager
def running(feeder: DashboardFeeder) -> Iterator[DashboardFeeder]:
    feeder.start()
    try:
        yield feeder
    finally:
        feeder.stop()


def test_many_submits_coalesce_to_the_newest_at_the_throttled_rate(cameras: dict[str, CameraModel]) -> None:
    sink = RecordingSink()
    with running(DashboardFeeder(sink, max_rate_hz=10.0)) as feeder:
        t0 = time.monotonic()
        for k in range(300):  # 300 states at ~600 Hz for 0.5 s
            feeder.submit(cameras, walking_scene(k, 0.0), {})
            time.sleep(1 / 600)
        elapsed_s = time.monotonic() - t0
        wait_until(lambda: sink.frameset_ids and sink.frameset_ids[-1] == 299)
        stats = feeder.stats()
    assert stats.submitted == 300
    # 10 Hz over the submit period, plus the immediate first draw and the final one.
    assert 2 <= len(sink.frameset_ids) <= elapsed_s * 10 + 3
    assert stats.drawn == len(sink.frameset_ids)
    assert sink.frameset_ids == sorted(sink.frameset_ids)
    assert sink.threads == {"dashboard-feeder"}


def test_submit_never_waits_for_a_slow_sink(cameras: dict[str, CameraModel]) -> None:
    sink = RecordingSink(draw_s=0.3)
    with running(DashboardFeeder(sink, max_rate_hz=100.0)) as feeder:
        feeder.submit(cameras, walking_scene(0, 0.0), {})
        time.sleep(0.05)  # the sink is now mid-draw
        worst_s = 0.0
        for k in range(1, 200):
            t = time.perf_counter()
            feeder.submit(cameras, walking_scene(k, 0.0), {})
            worst_s = max(worst_s, time.perf_counter() - t)
        wait_until(lambda: sink.frameset_ids[-1:] == [199])
    # A submit that waited for the sink would take the rest of its 0.3 s draw; half of that leaves
    # room for a loaded machine's scheduling without letting a wait through.
    assert worst_s < 0.15
    assert sink.frameset_ids == [0, 199]


def test_a_failing_update_is_counted_and_the_feeder_keeps_going(cameras: dict[str, CameraModel]) -> None:
    sink = RecordingSink(fail_on={1})
    with running(DashboardFeeder(sink, max_rate_hz=200.0)) as feeder:
        feeder.submit(cameras, walking_scene(1, 0.0), {})
        wait_until(lambda: feeder.stats().errors == 1)
        feeder.submit(cameras, walking_scene(2, 0.0), {})
        wait_until(lambda: sink.frameset_ids == [2])
        assert feeder.stats().drawn == 1


def test_stop_ends_the_thread_and_is_idempotent(cameras: dict[str, CameraModel]) -> None:
    sink = RecordingSink()
    feeder = DashboardFeeder(sink, max_rate_hz=1.0)
    feeder.start()
    feeder.submit(cameras, walking_scene(1, 0.0), {})
    wait_until(lambda: sink.frameset_ids == [1])
    feeder.submit(cameras, walking_scene(2, 0.0), {})  # waits out the 1 s interval ...
    t = time.monotonic()
    feeder.stop()  # ... which stop cuts short, dropping the pending state
    assert time.monotonic() - t < 0.5
    assert sink.frameset_ids == [1]
    assert not any(th.name == "dashboard-feeder" for th in threading.enumerate())
    feeder.stop()
    with pytest.raises(ValueError):
        DashboardFeeder(sink, max_rate_hz=0.0)


def test_feeding_a_real_dashboard(cameras: dict[str, CameraModel]) -> None:
    dash = Dashboard(port=0)
    dash.start()
    try:
        with running(DashboardFeeder(dash, max_rate_hz=30.0)) as feeder:
            for k in range(20):
                feeder.submit(cameras, walking_scene(k, k / 30), {"cam0": "live"})
            wait_until(lambda: dash.panel.readouts()["frameset"] == "19")
        assert dash.persons.drawn_ids() == {1, 2}
        assert dash.cameras.drawn_ids() == set(cameras)
    finally:
        dash.stop()
