"""`smartedge bench edge`: the JSON summary line (figures not bounded: the machine is shared)."""

from __future__ import annotations

import argparse
import json

import pytest

from smartedge.bench import edge


def test_json_summary_has_the_issue_keys_and_finds_everyone(capsys: pytest.CaptureFixture[str]) -> None:
    assert edge.main(argparse.Namespace(frames=30, threads=1, json=True)) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    s = json.loads(lines[-1])
    assert set(s) >= {"pose_ms_per_crop", "detector_ms", "fps", "bytes_per_person_frame", "fps_cpu",
                      "persons_found", "pose_cpu_ms_per_crop", "detector_cpu_ms"}
    assert set(s["fps"]) == set(s["fps_cpu"]) == {"1", "3", "6"}
    assert s["persons_found"] == {"1": 1.0, "3": 3.0, "6": 6.0}
    assert s["detector_ms"] > 0 and s["detector_cpu_ms"] > 0  # frame 30 ran the detector
    # CPU time of a stage cannot exceed its wall time by more than clock granularity.
    assert s["pose_cpu_ms_per_crop"] <= s["pose_ms_per_crop"] * 1.05 + 0.5
    assert all(v > 0 for v in [*s["fps"].values(), *s["fps_cpu"].values(), s["pose_ms_per_crop"]])
    assert 100 < s["bytes_per_person_frame"] < 600
