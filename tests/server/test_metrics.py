"""GET /metrics: the Prometheus text format, parsed back line by line."""

from __future__ import annotations

import asyncio
import math
import re
import threading
import time

import httpx
import pytest

from server.app import create_app
from server.metrics import (
    FUSION_BUCKETS_S,
    Histogram,
    HubMetrics,
    MetricsSnapshot,
    SensorSample,
    exposition,
    thread_cpu_seconds,
)
from server.settings import Settings

# name{labels} value — the sample line grammar of the text format (0.0.4).
SAMPLE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(?:[a-zA-Z_]\w*="(?:[^"\\]|\\.)*",?)*\})? (\S+)$')

# CPU the busy thread uses before it is read (s): well above the /proc clock's 10 ms tick.
SPIN_CPU_S = 0.1


def parse(text: str) -> dict[str, float]:
    """`name{labels}` -> value; checks every line is a comment or a well-formed sample."""
    assert text.endswith("\n")
    samples = {}
    for line in text.splitlines():
        if line.startswith("# HELP ") or line.startswith("# TYPE "):
            continue
        m = SAMPLE.match(line)
        assert m, f"malformed line {line!r}"
        samples[m.group(1) + (m.group(2) or "")] = float(m.group(3))
    return samples


def test_histogram_buckets_are_cumulative() -> None:
    h = Histogram((0.01, 0.1))
    for v in (0.005, 0.01, 0.05, 0.5, math.nan):
        h.observe(v)
    s = h.snapshot()
    assert s.cumulative_counts == (2, 3, 4)  # le is inclusive; NaN is ignored
    assert s.sum_s == pytest.approx(0.565)


def test_histogram_rejects_unsorted_buckets() -> None:
    with pytest.raises(ValueError, match="increasing"):
        Histogram((0.1, 0.01))


def test_exposition_of_a_snapshot() -> None:
    m = HubMetrics()
    m.fusion_s.observe(0.004)
    m.feedback_latency_s.observe(0.12)
    text = exposition(MetricsSnapshot(
        sensors=[SensorSample('cam "1"', 29.5, 3, 1, True)], pipeline_dropped_total=2, active_tracks=4,
        sensor_connections=1, viewer_connections=2, fusion_s=m.fusion_s.snapshot(),
        feedback_latency_s=m.feedback_latency_s.snapshot(), process_cpu_s=1.5,
        thread_cpu_s={"pipeline": 0.25}))
    samples = parse(text)
    assert samples["process_cpu_seconds_total"] == 1.5
    assert samples['smartedge_thread_cpu_seconds_total{thread="pipeline"}'] == 0.25
    assert samples['smartedge_percepts_per_second{sensor="cam \\"1\\""}'] == 29.5
    assert samples['smartedge_dropped_messages_total{source="sensor",sensor="cam \\"1\\""}'] == 3
    assert samples['smartedge_dropped_messages_total{source="pipeline"}'] == 2
    assert samples["smartedge_active_tracks"] == 4
    assert samples['smartedge_websocket_connections{kind="viewer"}'] == 2
    assert samples['smartedge_fusion_seconds_bucket{le="0.002"}'] == 0
    assert samples['smartedge_fusion_seconds_bucket{le="0.005"}'] == 1
    assert samples['smartedge_fusion_seconds_bucket{le="+Inf"}'] == 1
    assert samples["smartedge_fusion_seconds_count"] == 1
    assert samples["smartedge_feedback_latency_seconds_sum"] == pytest.approx(0.12)
    assert len([k for k in samples if k.startswith("smartedge_fusion_seconds_bucket")]) == \
        len(FUSION_BUCKETS_S) + 1
    assert "# TYPE smartedge_fusion_seconds histogram" in text


def test_metrics_route(server_settings: Settings) -> None:
    async def main() -> None:
        app = create_app(server_settings)
        async with app.router.lifespan_context(app):
            app.state.hub.metrics.fusion_s.observe(0.03)
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
                r = await c.post("/api/v1/sensors", json={"sensor_id": "cam_a"},
                                 headers={"Authorization": f"Bearer {server_settings.admin_token}"})
                assert r.status_code == 201
                r = await c.get("/metrics")
        assert r.status_code == 200
        assert r.headers["content-type"] == "text/plain; version=0.0.4; charset=utf-8"
        samples = parse(r.text)
        assert samples['smartedge_percepts_per_second{sensor="cam_a"}'] == 0
        assert samples['smartedge_sensor_connected{sensor="cam_a"}'] == 0
        assert samples['smartedge_fusion_seconds_bucket{le="0.033"}'] == 1
        assert samples['smartedge_websocket_connections{kind="sensor"}'] == 0
    asyncio.run(main())


def test_thread_cpu_seconds_reads_a_busy_thread_by_name() -> None:
    stop, spun = threading.Event(), threading.Event()

    def spin() -> None:
        while not stop.is_set():
            sum(range(1000))
            if time.thread_time() >= SPIN_CPU_S:
                spun.set()

    thread = threading.Thread(target=spin, name="metrics-test-spin", daemon=True)
    started_s = time.monotonic()
    thread.start()
    try:
        # Until the thread has used SPIN_CPU_S by its own clock, however long a loaded machine takes.
        assert spun.wait(60.0), "the spinning thread never got the CPU"
        cpu = thread_cpu_seconds(("metrics-test-spin", "not-running"))
        wall_s = time.monotonic() - started_s
    finally:
        stop.set()
        thread.join()
    assert set(cpu) == {"metrics-test-spin"}
    # It is that thread's own clock: at least what it had used (less the clock's 10 ms tick), and a
    # thread cannot use more CPU than the wall time it lived.
    assert SPIN_CPU_S - 0.02 <= cpu["metrics-test-spin"] <= wall_s + 0.01
    assert thread_cpu_seconds(("metrics-test-spin",)) == {}
