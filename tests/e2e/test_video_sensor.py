"""A video file through the real image pipeline and sensor daemon into a real backend.

A short MJPG video is written from the committed photos (tests/data) with cv2.VideoWriter; the
sensor daemon (in-process, real `VideoSource` paced at the file's frame times, real
`ImagePerception` with the shipped ONNX models) streams to `server.main.LiveServer` on loopback
with a registered sensor. Checks: the backend accepted every percept, persons with confident
joints arrived, the sensor's status (fps) reached the backend, and nothing the link put on the
socket could carry pixels (only contract messages, each smaller than 2 kB).
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

import edge_client.link as link_module
from api.codec import decode
from api.messages import Bye, Hello, Percepts, SensorStatus
from edge_client.daemon import Sensor
from edge_client.perception.image_pipeline import ImagePerception, ImagePipelineSettings
from edge_client.settings import Settings as SensorSettings
from edge_client.sources.video import VideoSource
from server.main import LiveServer
from server.settings import Settings as ServerSettings

DATA = Path(__file__).resolve().parents[1] / "data"
W, H, FPS, N_FRAMES = 640, 480, 12.0, 24
ADMIN = "admin-token-for-tests-0123456789"


def write_video(path: Path) -> Path:
    """N_FRAMES of the astronaut then Grace Hopper, letterboxed to W×H, panning 4 px a frame."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert writer.isOpened(), "OpenCV cannot write MJPG"
    photos = [cv2.imread(str(DATA / n)) for n in ("astronaut.jpg", "grace_hopper.jpg")]
    for k in range(N_FRAMES):
        photo = photos[k * 2 // N_FRAMES]
        s = 400 / photo.shape[0]
        tile = cv2.resize(photo, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        frame = np.full((H, W, 3), 90, np.uint8)
        x0 = 60 + 4 * (k % (N_FRAMES // 2))
        frame[40 : 40 + tile.shape[0], x0 : x0 + tile.shape[1]] = tile
        writer.write(frame)
    writer.release()
    return path


@pytest.mark.e2e
def test_video_file_sensor_streams_percepts_into_the_backend(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    video = write_video(tmp_path / "clip.avi")
    wire: list[bytes | str] = []
    real_encode = link_module.encode

    def spy(msg: Any, encoding: Any) -> bytes | str:
        out = real_encode(msg, encoding)
        wire.append(out)
        return out

    monkeypatch.setattr(link_module, "encode", spy)
    with LiveServer(ServerSettings(data_dir=tmp_path / "data", admin_token=ADMIN)) as live:
        r = httpx.post(f"{live.base_url}/api/v1/sensors", json={"sensor_id": "cam_video"},
                       headers={"Authorization": f"Bearer {ADMIN}"})
        assert r.status_code == 201, r.text
        settings = SensorSettings(server_url=live.base_url, sensor_id="cam_video", token=r.json()["token"],
                                  status_period_s=0.25)
        source = VideoSource(str(video))
        assert (source.intrinsics.width_px, source.intrinsics.height_px) == (W, H)
        perception = ImagePerception(ImagePipelineSettings(detector_period_s=1.0))
        summary = asyncio.run(asyncio.wait_for(Sensor(settings, source, perception).run(), 30.0))
        info = {s["sensor_id"]: s for s in httpx.get(f"{live.base_url}/api/v1/sensors").json()}["cam_video"]

    assert summary.perception_errors == 0 and summary.frames_perceived >= N_FRAMES // 2
    assert summary.frames_captured == summary.frames_perceived + summary.frames_dropped
    assert info["percepts_total"] == summary.frames_perceived and info["errors_total"] == 0
    assert info["fps_reported"] > 0  # SensorStatus from the daemon reached the backend
    messages = [decode(m) for m in wire]
    kinds = {type(m) for m in messages}
    assert {Hello, Percepts, SensorStatus, Bye} <= kinds <= {Hello, Percepts, SensorStatus, Bye}
    percepts = [m for m in messages if isinstance(m, Percepts)]
    assert len(percepts) == summary.frames_perceived
    persons = [p for m in percepts for p in m.persons]
    assert len(persons) >= len(percepts) - 2  # one person in view all along
    assert all(sum(c > 0 for c in p.confidence) >= 5 for p in persons)
    # No pixels: a single 640×480 grey frame is 307 200 B; the largest message is one person.
    assert max(len(m) for m in wire) < 2048
