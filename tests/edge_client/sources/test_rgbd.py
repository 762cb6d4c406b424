"""RGB-D recording folders: pairing by name, depth alignment checks, frames carry depth, spec."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_client.sources.rgbd import RGBDSource
from edge_client.sources.spec import SourceSpecError, parse_source


def write_recording(root: Path, n: int = 3, size: tuple[int, int] = (64, 48), camera: bool = True) -> Path:
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    w, h = size
    for k in range(n):
        cv2.imwrite(str(root / "color" / f"{k:06d}.png"), np.full((h, w, 3), 40 * k, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{k:06d}.png"), np.full((h, w), 1000 + k, np.uint16))
    if camera:
        (root / "camera.json").write_text(json.dumps({"intrinsics": {
            "K": [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]], "distortion_model": "radtan",
            "distortion": [0, 0, 0, 0, 0], "width_px": w, "height_px": h}}))
    return root


def test_frames_pair_colour_and_depth_by_name(tmp_path: Path) -> None:
    src = RGBDSource(write_recording(tmp_path / "rec"), realtime=False)
    frames = list(src.frames())
    assert [f.frame_index for f in frames] == [0, 1, 2]
    for k, f in enumerate(frames):
        assert f.payload.dtype == np.uint8 and f.payload[0, 0, 0] == 40 * k
        d = f.extra["depth_mm"]
        assert d.dtype == np.uint16 and d.shape == (48, 64) and int(d[0, 0]) == 1000 + k
    assert src.intrinsics.K[0][0] == pytest.approx(50.0)  # the folder's camera file


def test_missing_depth_and_misaligned_depth_are_errors(tmp_path: Path) -> None:
    root = write_recording(tmp_path / "a")
    (root / "depth" / "000001.png").unlink()
    with pytest.raises(ValueError, match="no depth image"):
        RGBDSource(root)
    root = write_recording(tmp_path / "b", camera=False)
    cv2.imwrite(str(root / "depth" / "000000.png"), np.zeros((24, 32), np.uint16))
    with pytest.raises(ValueError, match="not aligned"):
        RGBDSource(root)
    root = write_recording(tmp_path / "c", camera=False)
    cv2.imwrite(str(root / "depth" / "000000.png"), np.zeros((48, 64), np.uint8))
    with pytest.raises(ValueError, match="16-bit"):
        RGBDSource(root)


def test_rgbd_source_spec(tmp_path: Path) -> None:
    from edge_client.perception.image_pipeline import ImagePerception

    src, perception = parse_source(f"rgbd:{write_recording(tmp_path / 'rec')}")
    assert isinstance(src, RGBDSource) and isinstance(perception, ImagePerception)
    with pytest.raises(SourceSpecError, match="color/, depth/"):
        parse_source(f"rgbd:{tmp_path / 'nothing'}")
