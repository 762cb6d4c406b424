"""Recording format and ReplaySource: round trip, timing, looping, clear errors."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from edge_samples import EXTRINSICS, INTRINSICS, person

from api.messages import Feedback, Percepts
from edge_client.recording import (
    RECORDING_FORMAT,
    PerceptRecorder,
    RecordingError,
    RecordingHeader,
    iter_percepts,
    read_header,
)
from edge_client.sources.replay import RecordedPerception, ReplaySource

RATE_HZ = 50.0


def write_recording(path: Path, n: int = 5, t0: float = 1000.0) -> list[Percepts]:
    items = [Percepts(frame_index=10 + k, capture_time_s=t0 + k / RATE_HZ,
                      sent_time_s=t0 + k / RATE_HZ + 0.002, persons=[person(k)] * (k % 3),
                      feedback_delay_s=0.02, source_frame=300 + k)
             for k in range(n)]
    with PerceptRecorder(path, RecordingHeader("cam_1", INTRINSICS, EXTRINSICS)) as rec:
        for p in items:
            rec.write(p)
    return items


def test_round_trip(tmp_path: Path) -> None:
    items = write_recording(tmp_path / "r.jsonl")
    header = read_header(tmp_path / "r.jsonl")
    assert header == RecordingHeader("cam_1", INTRINSICS, EXTRINSICS)
    first = json.loads((tmp_path / "r.jsonl").read_text().splitlines()[0])
    assert first["format"] == RECORDING_FORMAT and first["version"] == 1
    assert list(iter_percepts(tmp_path / "r.jsonl")) == items


def test_replay_shifts_capture_times_to_now_and_keeps_spacing(tmp_path: Path) -> None:
    items = write_recording(tmp_path / "r.jsonl")
    source = ReplaySource(tmp_path / "r.jsonl", realtime=True)
    assert source.intrinsics == INTRINSICS and source.extrinsics_guess == EXTRINSICS
    assert source.nominal_rate_hz == pytest.approx(RATE_HZ)
    t_start = time.time()
    frames = list(source.frames())
    elapsed_s = time.time() - t_start
    assert elapsed_s >= 4 / RATE_HZ - 0.005, "paced at the recorded timing"
    assert frames[0].capture_time_s == pytest.approx(t_start, abs=0.05)
    assert [f.capture_time_s - frames[0].capture_time_s for f in frames] == \
        pytest.approx([k / RATE_HZ for k in range(5)])
    assert [f.frame_index for f in frames] == list(range(5))
    assert [f.source_frame for f in frames] == [p.source_frame for p in items]
    assert [f.extra["recorded_frame_index"] for f in frames] == [p.frame_index for p in items]
    perception = RecordedPerception()
    fb = Feedback(frameset_id=0, capture_time_s=0.0, source_capture_time_s=0.0, server_time_s=0.0, persons=[])
    assert [perception.perceive(f, fb) for f in frames] == [p.persons for p in items], "pass-through"


def test_replay_loops_seamlessly_and_stops_on_close(tmp_path: Path) -> None:
    write_recording(tmp_path / "r.jsonl", n=3)
    source = ReplaySource(tmp_path / "r.jsonl", realtime=False, loop=True, t0=5000.0)
    frames = []
    for f in source.frames():
        frames.append(f)
        if len(frames) == 7:
            source.close()
    assert len(frames) == 7
    assert [f.frame_index for f in frames] == list(range(7))
    assert [f.capture_time_s for f in frames] == pytest.approx([5000.0 + k / RATE_HZ for k in range(7)])


@pytest.mark.parametrize(("first_line", "message"), [
    ("not json", "header is not JSON"),
    ('{"format": "other", "version": 1}', "format"),
    ('{"format": "smartedge-percepts", "version": 9}', "version 9 is not supported"),
    ('{"format": "smartedge-percepts", "version": 1, "sensor_id": "a"}', "missing field 'intrinsics'"),
    ('{"format": "smartedge-percepts", "version": 1, "sensor_id": "a", "intrinsics": {"K": 1}}',
     "header field intrinsics.K"),
])
def test_bad_headers_are_named(tmp_path: Path, first_line: str, message: str) -> None:
    (tmp_path / "bad.jsonl").write_text(first_line + "\n")
    with pytest.raises(RecordingError, match=message):
        ReplaySource(tmp_path / "bad.jsonl")


def test_bad_lines_and_empty_recordings_are_named(tmp_path: Path) -> None:
    write_recording(tmp_path / "r.jsonl", n=2)
    with (tmp_path / "r.jsonl").open("a") as f:
        f.write('{"type": "percepts", "frame_index": -1, "capture_time_s": 1.0, "persons": []}\n')
    with pytest.raises(RecordingError, match=r"r.jsonl:4: .*frame_index"):
        list(iter_percepts(tmp_path / "r.jsonl"))
    with PerceptRecorder(tmp_path / "empty.jsonl", RecordingHeader("a", INTRINSICS)):
        pass
    with pytest.raises(RecordingError, match="no percepts"):
        ReplaySource(tmp_path / "empty.jsonl")
    with pytest.raises(RecordingError, match="not found"):
        ReplaySource(tmp_path / "missing.jsonl")
