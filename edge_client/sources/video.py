"""Image sources through OpenCV: a device index, a video file, an RTSP/HTTP URL or a folder of images.

Frames carry their capture time on the sensor clock (`time.time()` seconds): live sources stamp a
frame when it is grabbed; a video file is paced at its own frame times from the moment playback
starts; an image folder is paced at `rate_hz`. The payload is the BGR (or grey) uint8 image; it
never leaves the sensor process.

Throughput: a sensor that cannot keep up must work on the newest frame, not queue old ones. Live
sources are read by a background thread that keeps only the latest frame (`LatestFrame`); paced
files and folders skip frames whose successor is already due. Both count what they drop.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from api.camera import Extrinsics, Intrinsics
from api.camera_file import load_camera_file
from edge_client.sources.base import SourceFrame

IMAGE_SUFFIXES: Final = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"})
DEFAULT_RATE_HZ: Final = 30.0
# Without a camera file the lens is guessed: focal length = image width (≈ 53° horizontal field of
# view, typical of webcams), principal point at the centre, no distortion. Calibrate for real use.
GUESS_FOCAL_PER_WIDTH: Final = 1.0

Image = NDArray[np.uint8]


def guess_intrinsics(width: int, height: int) -> Intrinsics:
    f = GUESS_FOCAL_PER_WIDTH * width
    return Intrinsics(K=[[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]],
                      width_px=width, height_px=height)


def is_live(spec: str) -> bool:
    """Device indices ("0") and network streams (rtsp://, http://) are live; files are not."""
    return spec.isdigit() or "://" in spec


class LatestFrame:
    """Newest-frame-wins buffer between a reader thread and the consumer.

    `read` is called repeatedly in a thread and returns an image or None at the end of the stream.
    `get` blocks for a frame newer than the last one taken; frames overwritten before anyone took
    them are counted in `dropped`.
    """

    def __init__(self, read: Callable[[], Image | None], clock: Callable[[], float] = time.time) -> None:
        self._read, self._clock = read, clock
        self._cond = threading.Condition()
        self._frame: tuple[int, float, Image] | None = None
        self._taken = -1
        self._ended = False
        self._stop = False
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="frame-reader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i = 0
        while not self._stop:
            img = self._read()
            t = self._clock()
            with self._cond:
                if img is None:
                    self._ended = True
                    self._cond.notify_all()
                    return
                if self._frame is not None and self._frame[0] > self._taken:
                    self.dropped += 1
                self._frame = (i, t, img)
                self._cond.notify_all()
            i += 1

    def get(self, timeout_s: float = 5.0) -> tuple[int, float, Image] | None:
        """(reader index, capture time, image) of the newest untaken frame; None at the end."""
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._ended or (self._frame is not None and self._frame[0] > self._taken), timeout_s)
            if not ok or self._frame is None or self._frame[0] <= self._taken:
                return None
            self._taken = self._frame[0]
            return self._frame

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)


class VideoSource:
    """A `Source` of images from OpenCV (device index, file, URL) or from a folder of images.

    spec: "0" (device), a video path, "rtsp://…", or a folder; camera_file: OpenCV/our camera YAML
    or JSON (K, distortion, size) — else the lens is guessed (`guess_intrinsics`); rate_hz: pacing
    of folders (and the nominal rate reported); realtime: pace files/folders at their frame times
    (False: as fast as the consumer takes them, nothing dropped); loop: restart files at the end.
    """

    def __init__(self, spec: str, camera_file: str | Path | None = None, rate_hz: float | None = None,
                 realtime: bool = True, loop: bool = False) -> None:
        self.spec, self.realtime, self.loop = spec, realtime, loop
        self.dropped_frames = 0
        self._files: list[Path] = []
        self._cap: cv2.VideoCapture | None = None
        self._latest: LatestFrame | None = None
        path = Path(spec)
        if path.is_dir():
            self._files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise ValueError(f"{spec}: no images in folder")
            first = cv2.imread(str(self._files[0]), cv2.IMREAD_UNCHANGED)
            if first is None:
                raise ValueError(f"{self._files[0]}: cannot read image")
            h, w = first.shape[:2]
            fps = rate_hz or DEFAULT_RATE_HZ
        else:
            self._cap = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
            if not self._cap.isOpened():
                raise ValueError(f"{spec}: OpenCV cannot open this source")
            w = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            h = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            fps = rate_hz or (self._cap.get(cv2.CAP_PROP_FPS) or DEFAULT_RATE_HZ)
        self.nominal_rate_hz = float(fps) if 0 < fps <= 1000 else DEFAULT_RATE_HZ
        self.extrinsics_guess: Extrinsics | None = None
        if camera_file is not None:
            intr, self.extrinsics_guess = load_camera_file(camera_file)
            self.intrinsics = intr if (intr.width_px, intr.height_px) == (w, h) else intr.scaled_to(w, h)
        else:
            self.intrinsics = guess_intrinsics(w, h)

    def frames(self) -> Iterator[SourceFrame]:
        if self._files:
            yield from self._paced(self._folder_frames())
        elif is_live(self.spec):
            yield from self._live_frames()
        else:
            yield from self._paced(self._file_frames())

    def _folder_frames(self) -> Iterator[tuple[float, Image]]:
        """(media time s, image) of the folder, at `nominal_rate_hz`."""
        k = 0
        while True:
            for p in self._files:
                img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if img is not None:
                    yield k / self.nominal_rate_hz, img
                k += 1
            if not self.loop:
                return

    def _file_frames(self) -> Iterator[tuple[float, Image]]:
        assert self._cap is not None
        offset, last = 0.0, 0.0
        while True:
            ok, img = self._cap.read()
            if not ok:
                if not self.loop:
                    return
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                offset = last + 1.0 / self.nominal_rate_hz
                continue
            last = offset + self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            yield last, img

    def _paced(self, media: Iterator[tuple[float, Image]]) -> Iterator[SourceFrame]:
        """Frames stamped start + media time; when behind, skip to the newest frame that is due."""
        start = time.time()
        pending: tuple[float, Image] | None = None
        index = 0
        for t_media, img in media:
            if not self.realtime:
                yield SourceFrame(frame_index=index, capture_time_s=start + t_media, payload=img)
                index += 1
                continue
            due = start + t_media
            now = time.time()
            if pending is not None and due <= now:
                self.dropped_frames += 1  # the previous frame's successor is already due
            elif pending is not None:
                yield self._emit(pending, index)
                index += 1
            pending = (due, img)
            wait = due - time.time()
            if wait > 0:
                time.sleep(wait)
        if pending is not None:
            yield self._emit(pending, index)

    @staticmethod
    def _emit(pending: tuple[float, Image], index: int) -> SourceFrame:
        return SourceFrame(frame_index=index, capture_time_s=pending[0], payload=pending[1])

    def _live_frames(self) -> Iterator[SourceFrame]:
        assert self._cap is not None
        cap = self._cap

        def read() -> Image | None:
            ok, img = cap.read()
            return img if ok else None

        self._latest = LatestFrame(read)
        index = 0
        while (got := self._latest.get()) is not None:
            self.dropped_frames = self._latest.dropped
            yield SourceFrame(frame_index=index, capture_time_s=got[1], payload=got[2])
            index += 1

    def close(self) -> None:
        if self._latest is not None:
            self._latest.close()
        if self._cap is not None:
            self._cap.release()
