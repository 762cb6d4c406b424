"""An RGB-D recording: colour images with pixel-aligned 16-bit depth images, paced like a folder.

Layout of the folder (what RealSense / Azure Kinect exporters write, aligned to colour):

    <folder>/color/<name>.png|.jpg   colour frames (BGR or grey), sorted by name = time order
    <folder>/depth/<name>.png        uint16 depth in millimetres along +Z, same size, 0 = none
    <folder>/camera.(yaml|yml|json)  optional camera file of the colour camera (K, distortion, size)

A colour frame pairs with the depth image of the same file stem; colour frames without one are an
error (a recording whose streams do not line up gives wrong depths silently otherwise). Frames are
`SourceFrame`s whose payload is the colour image and whose `extra["depth_mm"]` is the (H, W) uint16
depth; neither leaves the sensor process.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from edge_client.sources.base import SourceFrame
from edge_client.sources.video import VideoSource

CAMERA_NAMES = ("camera.yaml", "camera.yml", "camera.json")


def read_depth(path: Path) -> NDArray[np.uint16]:
    """A 16-bit single-channel depth PNG (mm) → (H, W) uint16; ValueError for anything else."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise ValueError(f"{path}: cannot read depth image")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise ValueError(f"{path}: depth must be a 16-bit single-channel PNG in mm, got {d.dtype} {d.shape}")
    return d


class RGBDSource(VideoSource):
    """Colour + aligned depth from a recording folder (module docstring), paced at `rate_hz`."""

    def __init__(self, folder: str | Path, camera_file: str | Path | None = None,
                 rate_hz: float | None = None, realtime: bool = True, loop: bool = False) -> None:
        root = Path(folder)
        color, depth = root / "color", root / "depth"
        if not color.is_dir() or not depth.is_dir():
            raise ValueError(f"{root}: an RGB-D recording needs color/ and depth/ folders")
        if camera_file is None:
            camera_file = next((root / n for n in CAMERA_NAMES if (root / n).is_file()), None)
        super().__init__(str(color), camera_file=camera_file, rate_hz=rate_hz, realtime=realtime, loop=loop)
        depths = {p.stem: p for p in depth.iterdir() if p.suffix.lower() == ".png"}
        missing = [p.name for p in self._files if p.stem not in depths]
        if missing:
            raise ValueError(f"{root}: no depth image for colour frame(s) {', '.join(missing[:3])}")
        self._depths = [depths[p.stem] for p in self._files]
        first = read_depth(self._depths[0])
        if first.shape != (self.intrinsics.height_px, self.intrinsics.width_px):
            raise ValueError(f"{self._depths[0]}: depth {first.shape[::-1]} is not aligned to the colour "
                             f"size {self.intrinsics.width_px}×{self.intrinsics.height_px}")

    def _folder_frames(self) -> Iterator[tuple[float, tuple[NDArray[np.uint8], NDArray[np.uint16]]]]:  # type: ignore[override]
        """(media time s, (colour, depth mm)) of the recording, at `nominal_rate_hz`."""
        k = 0
        while True:
            for c, d in zip(self._files, self._depths, strict=True):
                img = cv2.imread(str(c), cv2.IMREAD_UNCHANGED)
                if img is not None:
                    yield k / self.nominal_rate_hz, (img, read_depth(d))
                k += 1
            if not self.loop:
                return

    def frames(self) -> Iterator[SourceFrame]:
        for f in self._paced(self._folder_frames()):  # type: ignore[arg-type]
            colour, depth = f.payload
            f.payload = colour
            f.extra["depth_mm"] = depth
            yield f
