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
    def __init__(self, draw_s: float = 0.0, fail_on: set[int] | None = None,
                 hold: threading.Event | None = None) -> None:
        self.draw_s = draw_s
        self.hold = hold  # when given, a draw lasts until it is set
        self.entered = threading.Event()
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
        self.entered.set()
        time.sleep(self.draw_s)
        if self.hold is not None:
            self.hold.wait()
        if scene.frameset_id in self.fail_on:
            raise RuntimeError(f"bad frameset {scene.frameset_id}")
        self.frameset_ids.append(scene.frameset_id)
        self.drawn.set()


def wait_until(predicate: Callable[[], object], timeout_s: float = 30.0) -> None:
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
    release = threading.Event()
    sink = RecordingSink(hold=release)  # its draw lasts until released: a waiting submit would hang
    with running(DashboardFeeder(sink, max_rate_hz=100.0)) as feeder:
        feeder.submit(cameras, walking_scene(0, 0.0), {})
        assert sink.entered.wait(30.0), "the first state was never drawn"

        def submit_all() -> None:
            for k in range(1, 200):
                feeder.submit(cameras, walking_scene(k, 0.0), {})

        producer = threading.Thread(target=submit_all)
        producer.start()
        producer.join(30.0)  # generous for a loaded machine; the sink is still mid-draw meanwhile
        submitted_while_held = not producer.is_alive()
        release.set()
        producer.join()
        wait_until(lambda: sink.frameset_ids[-1:] == [199])
    assert submitted_while_held, "a submit waited for the sink"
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
    feeder = DashboardFeeder(sink, max_rate_hz=0.01)
    feeder.start()
    feeder.submit(cameras, walking_scene(1, 0.0), {})
    wait_until(lambda: sink.frameset_ids == [1])
    feeder.submit(cameras, walking_scene(2, 0.0), {})  # waits out the 100 s interval ...
    t = time.monotonic()
    feeder.stop()  # ... which stop cuts short, dropping the pending state
    # Generous for a loaded machine, and far below the 100 s a stop that waited would take.
    assert time.monotonic() - t < 30.0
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
