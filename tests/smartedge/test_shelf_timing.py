"""bench shelf's timing breakdown, read from the files the live run leaves (no processes)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from smartedge.bench.shelf import feedback_latencies_ms, feedback_latency_parts_ms, sensor_frames_dropped


def _fb_line(capture_s: float, server_s: float, arrival_s: float) -> str:
    return json.dumps({"source_capture_time_s": capture_s, "server_time_s": server_s, "arrival_time_s": arrival_s,
                       "capture_time_s": capture_s + 0.04, "frameset_id": 0, "persons": 1,
                       "round_trip_ms": (arrival_s - capture_s) * 1e3})


def test_latency_splits_at_the_fusion_start(tmp_path: Path) -> None:
    a, b = tmp_path / "a.fb.jsonl", tmp_path / "b.fb.jsonl"
    a.write_text(_fb_line(100.000, 100.012, 100.020) + "\n" + _fb_line(100.040, 100.047, 100.061) + "\n")
    b.write_text(_fb_line(100.000, 100.015, 100.030) + "\n")
    parts = feedback_latency_parts_ms([a, b, tmp_path / "missing.fb.jsonl"])
    assert parts["capture_to_fusion"] == pytest.approx([12.0, 7.0, 15.0], abs=1e-6)
    assert parts["fusion_to_arrival"] == pytest.approx([8.0, 14.0, 15.0], abs=1e-6)
    # the halves add up to the round trip the sensor logged
    for up, down, total in zip(parts["capture_to_fusion"], parts["fusion_to_arrival"], parts["round_trip"],
                               strict=True):
        assert up + down == pytest.approx(total, abs=1e-6)
    assert feedback_latencies_ms([a, b]) == parts["round_trip"]


def test_dropped_frames_sum_the_sensors_final_stats(tmp_path: Path) -> None:
    assert sensor_frames_dropped(tmp_path) is None
    stats = {"sensor_id": "shelf_0", "frames_captured": 301, "frames_dropped": 9}
    (tmp_path / "sensor-shelf_0.log").write_text(
        "2026-12-12 12:36:02 INFO edge_client.link: connected\n" + json.dumps(stats) + "\n")
    (tmp_path / "sensor-shelf_1.log").write_text(json.dumps(stats | {"frames_dropped": 2}) + "\ntrailing text\n")
    (tmp_path / "server.log").write_text(json.dumps({"frames_dropped": 100}) + "\n")  # not a sensor
    assert sensor_frames_dropped(tmp_path) == 11
