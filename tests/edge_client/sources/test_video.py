"""OpenCV sources: video file, image folder, newest-frame-wins dropping."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_client.sources.video import LatestFrame, VideoSource, guess_intrinsics


def write_video(path: Path, n: int, fps: float = 20.0, size: tuple[int, int] = (160, 120)) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert w.isOpened()
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, : 8 * (i + 1)] = 255  # frame i has a white band 8·(i+1) px wide
        w.write(img)
    w.release()


def test_video_file_frames_in_order_with_capture_times(tmp_path: Path) -> None:
    p = tmp_path / "v.avi"
    write_video(p, 10)
    src = VideoSource(str(p), realtime=False)
    assert (src.intrinsics.width_px, src.intrinsics.height_px) == (160, 120)
    assert src.nominal_rate_hz == pytest.approx(20.0)
    frames = list(src.frames())
    src.close()
    assert [f.frame_index for f in frames] == list(range(10))
    bands = [int((f.payload[60, :, 0] > 128).sum()) for f in frames]
    assert bands == [8 * (i + 1) for i in range(10)]
    dt = np.diff([f.capture_time_s for f in frames])
    np.testing.assert_allclose(dt, 0.05, atol=1e-3)


def test_paced_file_drops_old_frames_when_the_consumer_is_slow(tmp_path: Path) -> None:
    p = tmp_path / "v.avi"
    write_video(p, 20, fps=50.0)  # 0.4 s of video
    src = VideoSource(str(p), realtime=True)
    got = []
    for f in src.frames():
        got.append(f)
        time.sleep(0.06)  # a 3-frame-period consumer
    src.close()
    assert src.dropped_frames > 0 and len(got) + src.dropped_frames == 20
    assert np.all(np.diff([f.capture_time_s for f in got]) > 0)
    # The newest frame wins: the last frame is always delivered.
    assert int((got[-1].payload[0, :, 0] > 128).sum()) == 8 * 20


def test_image_folder_source_and_camera_file(tmp_path: Path) -> None:
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), np.full((60, 80), 40 * i, np.uint8))
    cam = tmp_path / "cam.yaml"
    cam.write_text("intrinsics:\n  K: [[100, 0, 79.5], [0, 100, 59.5], [0, 0, 1]]\n"
                   "  distortion: [0.1, 0, 0, 0, 0]\n  width_px: 160\n  height_px: 120\n")
    src = VideoSource(str(tmp_path), camera_file=cam, rate_hz=10.0, realtime=False)
    frames = list(src.frames())
    assert [int(f.payload[0, 0]) for f in frames] == [0, 40, 80]
    np.testing.assert_allclose(np.diff([f.capture_time_s for f in frames]), 0.1, atol=1e-6)
    # The camera file was for 160×120; the stream is 80×60, so K is scaled.
    assert src.intrinsics.width_px == 80 and src.intrinsics.K[0][0] == pytest.approx(50.0)
    assert src.intrinsics.distortion[0] == pytest.approx(0.1)


def test_latest_frame_keeps_only_the_newest() -> None:
    produced = iter(range(200))
    gate = threading.Event()

    def read() -> np.ndarray | None:
        i = next(produced, None)
        if i is None:
            gate.set()
            return None
        return np.full((2, 2), i % 256, np.uint8)

    latest = LatestFrame(read)
    gate.wait(2.0)
    got = latest.get(timeout_s=1.0)
    assert got is not None and got[0] == 199  # everything before was overwritten
    assert latest.dropped == 199
    assert latest.get(timeout_s=0.2) is None  # ended, nothing newer
    latest.close()


def test_guessed_lens_and_bad_source() -> None:
    k = guess_intrinsics(640, 480)
    assert k.K[0][2] == pytest.approx(319.5)
    with pytest.raises(ValueError, match="cannot open"):
        VideoSource("/nonexistent/video.mp4")
