"""The Sensor process loop with a fake source/perception and the in-test backend."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from edge_fake_backend import FakeBackend, wait_until
from edge_samples import EXTRINSICS, INTRINSICS, free_port, person

from api.messages import Bye, Feedback, Hello, Percepts, PersonPercept, SensorStatus
from edge_client.daemon import MovingAverage, Sensor, SensorSummary
from edge_client.recording import iter_percepts, read_header
from edge_client.settings import Settings
from edge_client.sources.base import SourceFrame
from edge_client.sources.replay import RecordedPerception, ReplaySource

TOKEN = "secret-token"


class FakeSource:
    """n frames at rate_hz, paced in real time, payload = the frame index."""

    def __init__(self, n_frames: int, rate_hz: float) -> None:
        self.intrinsics = INTRINSICS
        self.extrinsics_guess = EXTRINSICS
        self.nominal_rate_hz = rate_hz
        self.n_frames = n_frames
        self._closed = threading.Event()

    def frames(self) -> Iterator[SourceFrame]:
        t0 = time.time()
        for k in range(self.n_frames):
            t = t0 + k / self.nominal_rate_hz
            if t > time.time() and self._closed.wait(t - time.time()):
                return
            yield SourceFrame(frame_index=k, capture_time_s=t, payload=k)

    def close(self) -> None:
        self._closed.set()


class FakePerception:
    """One person per frame; blocks for `busy_s` (a slow network) and remembers the feedback it got."""

    def __init__(self, busy_s: float = 0.0) -> None:
        self.busy_s = busy_s
        self.feedback_seen: list[Feedback | None] = []

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]:
        self.feedback_seen.append(feedback)
        if self.busy_s:
            time.sleep(self.busy_s)
        return [person(float(frame.payload))]


def settings(url: str, **kw: object) -> Settings:
    base: dict[str, object] = {"server_url": url, "sensor_id": "cam_3", "token": TOKEN,
                               "backoff_initial_s": 0.02, "backoff_max_s": 0.2, "status_period_s": 0.1}
    return Settings(**{**base, **kw})


def test_streams_every_frame_takes_feedback_records_and_says_bye(tmp_path: Path) -> None:
    async def scenario() -> tuple[Sensor, FakeBackend, FakePerception]:
        backend = FakeBackend(token=TOKEN)
        await backend.start()
        perception = FakePerception()
        sensor = Sensor(settings(backend.url), FakeSource(30, 30.0), perception,
                        record_path=tmp_path / "rec.jsonl", feedback_log_path=tmp_path / "fb.jsonl")
        await asyncio.wait_for(sensor.run(), 10.0)
        await backend.stop()
        return sensor, backend, perception

    sensor, backend, perception = asyncio.run(scenario())
    hello = backend.received[0].message
    assert isinstance(hello, Hello)
    assert hello.intrinsics == INTRINSICS and hello.extrinsics_guess == EXTRINSICS
    assert hello.nominal_rate_hz == 30.0
    sent = backend.messages(Percepts)
    recorded = list(iter_percepts(tmp_path / "rec.jsonl"))
    assert [p.frame_index for p in sent] == [p.frame_index for p in recorded], "link lost nothing"
    assert isinstance(backend.received[-1].message, Bye)
    assert backend.messages(SensorStatus), "status about every status_period_s"
    s = sensor.summary
    assert s.frames_captured == 30 and s.frames_perceived + s.frames_dropped == 30
    # An idle perception keeps up with 30 Hz; a loaded machine drops frames (newest wins), so only:
    # enough were perceived for the feedback loop below.
    assert s.frames_perceived >= 3
    assert s.link["percepts_sent"] == s.frames_perceived
    assert s.link["feedback_received"] >= s.frames_perceived - 1
    # Feedback: measured delay moved off its initial 0.10 s towards the loopback round trip.
    assert sensor.feedback_delay.samples >= s.frames_perceived - 1
    assert 0.0 <= sensor.feedback_delay.value < 0.10
    assert sent[-1].feedback_delay_s < 0.10
    assert sensor.latest_feedback is not None
    assert any(fb is not None for fb in perception.feedback_seen), "perception got the latest feedback"
    # The recording holds exactly what was handed to the link, with the announced camera.
    header = read_header(tmp_path / "rec.jsonl")
    assert header.sensor_id == "cam_3" and header.intrinsics == INTRINSICS
    assert [p.persons for p in recorded] == [[person(float(p.frame_index))] for p in recorded]
    lines = [json.loads(x) for x in (tmp_path / "fb.jsonl").read_text().splitlines()]
    assert len(lines) == s.link["feedback_received"]
    assert all(x["arrival_time_s"] >= x["source_capture_time_s"] and x["round_trip_ms"] >= 0 for x in lines)


def test_keeps_perceiving_without_a_backend_and_resumes_when_it_comes() -> None:
    async def scenario() -> tuple[Sensor, FakeBackend]:
        port = free_port()
        backend = FakeBackend(token=TOKEN)
        sensor = Sensor(settings(f"http://127.0.0.1:{port}"), FakeSource(60, 50.0), FakePerception())
        run = asyncio.create_task(sensor.run())
        await wait_until(lambda: sensor.summary.frames_perceived >= 15, what="perceiving alone")
        assert not sensor.link.connected and sensor.link.buffered >= 15
        await backend.start(port)
        await asyncio.wait_for(run, 10.0)
        await backend.stop()
        return sensor, backend

    sensor, backend = asyncio.run(scenario())
    s = sensor.summary
    # At least the 15 perceived before the backend came (35 of 60 at load 17: newest wins when late).
    assert s.frames_perceived + s.frames_dropped == 60 and s.frames_perceived >= 15
    delivered = [p.frame_index for p in backend.messages(Percepts)]
    assert len(delivered) == s.frames_perceived and delivered == sorted(delivered)
    assert delivered[0] == 0, "percepts from before the backend came were buffered and delivered"
    assert sensor.link.stats.connect_failures >= 1


def test_a_slow_perception_drops_frames_newest_wins() -> None:
    async def scenario() -> Sensor:
        sensor = Sensor(settings(f"http://127.0.0.1:{free_port()}"), FakeSource(40, 200.0),
                        FakePerception(busy_s=0.03))
        await asyncio.wait_for(sensor.run(), 10.0)
        return sensor

    sensor = asyncio.run(scenario())
    s = sensor.summary
    assert s.frames_captured == 40
    assert s.frames_dropped > 10
    assert s.frames_perceived + s.frames_dropped == 40
    assert sensor.link.buffered == s.frames_perceived


def test_duration_and_max_frames_stop_the_sensor() -> None:
    async def scenario() -> tuple[Sensor, Sensor, float]:
        url = f"http://127.0.0.1:{free_port()}"
        by_frames = Sensor(settings(url), FakeSource(1000, 100.0), FakePerception(), max_frames=5)
        await asyncio.wait_for(by_frames.run(), 5.0)
        t = time.monotonic()
        by_time = Sensor(settings(url), FakeSource(1000, 100.0), FakePerception(), duration_s=0.3)
        await asyncio.wait_for(by_time.run(), 5.0)
        return by_frames, by_time, time.monotonic() - t

    by_frames, by_time, elapsed_s = asyncio.run(scenario())
    assert by_frames.summary.frames_perceived == 5
    # Stops by time (lower bound); the wait_for above bounds it from above without a wall-clock test.
    assert elapsed_s >= 0.3
    # Paced at 100 Hz: no more frames than its lifetime allows (a loaded machine perceives fewer).
    assert 1 <= by_time.summary.frames_perceived <= 100 * elapsed_s + 1


def test_feedback_delay_is_a_moving_average_from_0_1_s() -> None:
    sensor = Sensor(settings("http://127.0.0.1:1"), FakeSource(1, 30.0), FakePerception())
    assert sensor.feedback_delay.value == pytest.approx(0.10)
    fb = Feedback(frameset_id=0, capture_time_s=100.05, source_capture_time_s=100.0, server_time_s=100.01,
                  persons=[])
    sensor._on_feedback(fb, 100.02)
    assert sensor.feedback_delay.value == pytest.approx(0.10 + 0.1 * (0.02 - 0.10))
    sensor._on_feedback(fb, 99.0)  # arrival before capture: unsynchronised clocks, not a sample
    assert sensor.feedback_delay.samples == 1
    assert sensor.latest_feedback is fb
    older = fb.model_copy(update={"capture_time_s": 99.0, "source_capture_time_s": 99.95})
    sensor._on_feedback(older, 100.03)
    assert sensor.feedback_delay.samples == 2
    assert sensor.latest_feedback is fb, "late feedback for an older frame does not replace newer"
    sensor.link._backlog_captures.append(95.0)
    backlogged = fb.model_copy(update={"source_capture_time_s": 95.0, "capture_time_s": 101.0})
    sensor._on_feedback(backlogged, 100.04)
    assert sensor.feedback_delay.samples == 2, "an outage's backlog is not a loop-delay sample"
    assert sensor.latest_feedback is backlogged
    avg = MovingAverage(1.0, 0.5)
    assert avg.update(0.0) == 0.5 and avg.update(0.0) == 0.25


def test_a_recording_replays_into_the_same_percepts(tmp_path: Path) -> None:
    async def record() -> None:
        sensor = Sensor(settings(f"http://127.0.0.1:{free_port()}"), FakeSource(10, 100.0), FakePerception(),
                        record_path=tmp_path / "rec.jsonl")
        await sensor.run()

    asyncio.run(record())
    original = list(iter_percepts(tmp_path / "rec.jsonl"))

    async def replay() -> tuple[FakeBackend, Sensor]:
        backend = FakeBackend(token=TOKEN)
        await backend.start()
        source = ReplaySource(tmp_path / "rec.jsonl", realtime=True)
        sensor = Sensor(settings(backend.url, encoding="json"), source, RecordedPerception())
        await asyncio.wait_for(sensor.run(), 30.0)
        await backend.stop()
        return backend, sensor

    t_start = time.time()
    backend, sensor = asyncio.run(replay())
    replayed = backend.messages(Percepts)
    # Every recorded frame was replayed: sent, or dropped by the sensor (newest wins) under load.
    assert original and replayed
    assert sensor.summary.frames_captured == len(original)
    assert len(replayed) == sensor.summary.frames_perceived == len(original) - sensor.summary.frames_dropped
    # Replay frame k is recording line k (a frame dropped under load leaves a gap, never a mix-up).
    assert all(p.persons == original[p.frame_index].persons for p in replayed)
    start_s = replayed[0].capture_time_s - (original[replayed[0].frame_index].capture_time_s
                                            - original[0].capture_time_s)
    assert start_s >= t_start, "capture times shifted to now"
    assert [p.capture_time_s - start_s for p in replayed] == pytest.approx(
        [original[p.frame_index].capture_time_s - original[0].capture_time_s for p in replayed], abs=1e-6)


class StallingPerception(FakePerception):
    """Instant, except that the first frame perceived from `stall_at` on blocks for `stall_s` (the
    machine stalled the sensor); from it on, not at it: a loaded machine may drop frame `stall_at`."""

    def __init__(self, stall_at: int, stall_s: float) -> None:
        super().__init__()
        self.stall_at, self.stall_s = stall_at, stall_s
        self.stalled = False

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]:
        if frame.frame_index >= self.stall_at and not self.stalled:
            self.stalled = True
            time.sleep(self.stall_s)
        return super().perceive(frame, feedback)


def run_with_a_stall(catch_up_s: float) -> SensorSummary:
    """30 frames at 50 Hz whose perception stalls 0.15 s on frame 10: seven frames fall due meanwhile."""
    async def scenario() -> Sensor:
        sensor = Sensor(settings(f"http://127.0.0.1:{free_port()}", catch_up_s=catch_up_s), FakeSource(30, 50.0),
                        StallingPerception(stall_at=10, stall_s=0.15))
        await asyncio.wait_for(sensor.run(), 10.0)
        return sensor

    return asyncio.run(scenario()).summary


def test_after_a_short_stall_the_late_frames_are_caught_up_not_dropped() -> None:
    s = run_with_a_stall(catch_up_s=2.0)  # slack for a loaded machine
    assert s.frames_dropped == 0 and s.frames_perceived == 30
    assert s.frames_caught_up >= 6


def test_catch_up_zero_keeps_newest_wins_after_a_stall() -> None:
    s = run_with_a_stall(catch_up_s=0.0)
    assert s.frames_caught_up == 0 and s.frames_dropped >= 5
    assert s.frames_perceived + s.frames_dropped == 30
