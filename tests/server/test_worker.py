"""Pipeline worker thread, pass-through pipeline, outgoing queue and rate meters."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Mapping

import pytest
from server_factories import view

from api.camera import CameraModel
from api.messages import Bye, Feedback
from server.fusion.passthrough import PassThroughPipeline
from server.fusion.types import Frameset, FusionOutput
from server.ingest.outbox import Outbox
from server.ingest.stats import RateMeter
from server.worker import Job, PipelineWorker


def frameset(fid: int, sensor_ids: tuple[str, ...] = ("a", "b")) -> Frameset:
    views = {sid: view(sid, 10.0 + 0.001 * i, 10.01) for i, sid in enumerate(sensor_ids)}
    return Frameset(frameset_id=fid, capture_time_s=10.0 + 0.001 * (len(sensor_ids) - 1), views=views)


def test_passthrough_answers_every_sensor_with_valid_feedback() -> None:
    out = PassThroughPipeline().process(frameset(3), {}, {"a": 0.05, "b": 0.1}, now_s=11.0)
    assert out.scene.frameset_id == 3 and out.scene.persons == []
    assert out.scene.sensors_in_frameset == ["a", "b"]
    assert set(out.feedback) == {"a", "b"}
    fb = out.feedback["a"]
    assert isinstance(fb, Feedback) and fb.persons == [] and fb.frameset_id == 3
    assert fb.capture_time_s == pytest.approx(10.05) and fb.source_capture_time_s == 10.0
    assert out.feedback["b"].capture_time_s == pytest.approx(10.101)


class Gate:
    """A pipeline that blocks until released and fails on a chosen frameset."""

    def __init__(self, fail_on: int) -> None:
        self.release = threading.Event()
        self.fail_on = fail_on

    def process(self, frameset: Frameset, cameras: Mapping[str, CameraModel],
                pipeline_delay_s: Mapping[str, float], now_s: float) -> FusionOutput:
        self.release.wait(5.0)
        if frameset.frameset_id == self.fail_on:
            raise RuntimeError("pipeline bug")
        return PassThroughPipeline().process(frameset, cameras, pipeline_delay_s, now_s)


def test_worker_drops_oldest_when_behind_and_survives_a_failing_frameset() -> None:
    outputs: list[FusionOutput] = []
    done = threading.Event()
    gate = Gate(fail_on=5)

    def on_output(out: FusionOutput) -> None:
        outputs.append(out)
        if out.scene.frameset_id == 6:
            done.set()

    worker = PipelineWorker(gate, on_output, maxlen=2)
    worker.start()
    worker.submit(Job(frameset(0), {}, {}))
    for fid in range(1, 7):  # 0 is (probably) in process; the queue keeps only the newest two
        worker.submit(Job(frameset(fid), {}, {}))
    gate.release.set()
    assert done.wait(5.0)
    worker.stop()
    ids = [o.scene.frameset_id for o in outputs]
    assert ids[-1] == 6 and 5 not in ids and ids == sorted(ids)
    assert worker.dropped_total >= 3 and worker.failed_total == 1
    assert all(o.fusion_ms > 0 for o in outputs)


def test_outbox_is_bounded_and_drops_oldest() -> None:
    async def main() -> None:
        box = Outbox(maxlen=3)
        for i in range(5):
            box.put(Bye(reason=str(i)))
        assert len(box) == 3 and box.dropped_total == 2
        got = [(await box.get()).reason for _ in range(3)]  # type: ignore[attr-defined]
        assert got == ["2", "3", "4"]
        waiter = asyncio.create_task(box.get())
        await asyncio.sleep(0.01)
        assert not waiter.done()
        box.put(Bye(reason="late"))
        assert (await asyncio.wait_for(waiter, 1.0)).reason == "late"  # type: ignore[attr-defined]

    asyncio.run(main())


def test_rate_meter_is_a_moving_average_over_its_window() -> None:
    meter = RateMeter(window_s=2.0)
    for k in range(60):  # 30 Hz for 2 s
        meter.add(100, k / 30)
    assert meter.rate(59 / 30) == pytest.approx(30 * 100, rel=0.05)
    assert meter.rate(10.0) == 0.0
