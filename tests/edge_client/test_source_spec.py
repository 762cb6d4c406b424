"""--source strings: the three schemes, and errors that say what is wrong."""

from __future__ import annotations

from pathlib import Path

import pytest
from edge_samples import INTRINSICS

from edge_client.perception.topdown import TopDownPerception
from edge_client.recording import PerceptRecorder, RecordingHeader
from edge_client.sources.replay import RecordedPerception, ReplaySource
from edge_client.sources.sim import SimSource
from edge_client.sources.spec import SourceOptions, SourceSpecError, parse_source

SHELF = Path(__file__).resolve().parents[3] / "shared" / "data" / "shelf"


@pytest.mark.parametrize(("spec", "message"), [
    ("camera0", "unknown source; use one of sim:"),
    ("depth:clip.bag", "unknown source"),
    ("sim:", "name the scene"),
    ("sim:room?persons=many", "persons must be an integer, got 'many'"),
    ("sim:room?persons=-2", "persons must be ≥ 0"),
    ("sim:room?cameras=0", "cameras must be positive"),
    ("sim:room?speed=2", "unknown option 'speed'; allowed: persons, seed, cameras, camera"),
    ("sim:room?persons", "key=value"),
    ("sim:attic", "unknown scene 'attic'"),
    ("sim:room?cameras=2&camera=cam_7", "no camera 'cam_7'; it has: cam_0, cam_1"),
    ("replay:", "give the recording"),
    ("replay:/nonexistent/run.jsonl", "recording '/nonexistent/run.jsonl' not found"),
    ("replay:run.jsonl?loop=maybe", "loop must be 0 or 1"),
    ("shelf:only-a-dir", "use shelf:<dir>:<cam>"),
    ("shelf:/nonexistent:0", "Shelf folder '/nonexistent' not found"),
    ("video:", "give a video file"),
    ("video:/nonexistent.mp4", "'/nonexistent.mp4' not found"),
])
def test_errors_are_clear(spec: str, message: str) -> None:
    with pytest.raises(SourceSpecError, match=message.replace("?", r"\?")):
        parse_source(spec, SourceOptions(camera_id="cam_0"))


def test_sim_needs_a_camera() -> None:
    with pytest.raises(SourceSpecError, match="which camera"):
        parse_source("sim:room", SourceOptions(camera_id=None))


def test_sim_spec_builds_the_world_camera_and_top_down_perception() -> None:
    source, perception = parse_source("sim:room?persons=2&seed=3&cameras=4&camera=cam_2",
                                      SourceOptions(camera_id="ignored", rate_hz=15.0, world_epoch_s=0.0))
    assert isinstance(source, SimSource) and isinstance(perception, TopDownPerception)
    assert source.camera_id == "cam_2" and source.nominal_rate_hz == 15.0
    assert sorted(source.world.cameras) == ["cam_0", "cam_1", "cam_2", "cam_3"]
    assert source.world.n_persons == 2 and source.world.seed == 3
    assert source.intrinsics == source.world.cameras["cam_2"].intrinsics
    assert source.extrinsics_guess is not None


def test_replay_spec_with_options(tmp_path: Path) -> None:
    path = tmp_path / "run?.jsonl"  # a '?' in the file name without options stays part of the path
    with PerceptRecorder(path, RecordingHeader("a", INTRINSICS)) as rec:
        from edge_samples import person

        from api.messages import Percepts

        rec.write(Percepts(frame_index=0, capture_time_s=1.0, persons=[person()]))
    source, perception = parse_source(f"replay:{path}")
    assert isinstance(source, ReplaySource) and isinstance(perception, RecordedPerception)
    assert source.realtime and not source.loop
    source, _ = parse_source(f"replay:{path}?loop=1&realtime=0", SourceOptions(start_time_s=7.0))
    assert isinstance(source, ReplaySource)
    assert source.loop and not source.realtime and source.t0 == 7.0


@pytest.mark.skipif(not (SHELF / "calibration.json").is_file(), reason="Shelf data not present")
def test_shelf_spec() -> None:
    from edge_client.perception.bottomup import BottomUpPerception

    source, perception = parse_source(f"shelf:{SHELF}:0")
    assert isinstance(perception, BottomUpPerception)
    assert source.nominal_rate_hz > 0
    with pytest.raises(SourceSpecError, match="camera '9'"):
        parse_source(f"shelf:{SHELF}:9")


def test_video_spec_runs_the_image_pipeline(tmp_path: Path) -> None:
    import cv2
    import numpy as np

    from edge_client.perception.image_pipeline import ImagePerception
    from edge_client.sources.video import VideoSource

    for k in range(2):
        cv2.imwrite(str(tmp_path / f"{k:03d}.png"), np.zeros((48, 64, 3), np.uint8))
    source, perception = parse_source(f"video:{tmp_path}")
    assert isinstance(source, VideoSource) and isinstance(perception, ImagePerception)
    assert (source.intrinsics.width_px, source.intrinsics.height_px) == (64, 48)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceSpecError, match="no images"):
        parse_source(f"video:{tmp_path / 'empty'}")
