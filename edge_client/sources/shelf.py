"""Replay of one camera of the Shelf benchmark's OpenPose BODY25 detections, in real time.

Files (../shared/data/shelf/README.md): `calibration.json` (per camera K 3×3 and RT 3×4 world→camera,
row-major, metres; 1032×776, no distortion) and `detection/{cam}.txt` — header `4 <nframes>`, then
per frame 25 joint blocks (`n`, then a 3×n matrix: x and y normalised to [0, 1], confidence) and
26 limb affinity matrices n_a×n_b in `BODY25_LIMBS` order. File frame f is Shelf frame 300 + f.

Frame rate: the data README does not state one. Shelf was recorded as a video; 25 Hz is assumed
here (`SHELF_FPS`) and is a constructor argument — it only sets the replay pace and capture-time
spacing, not any geometry.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from api.camera import Extrinsics, Intrinsics, invert_rigid
from edge_client.perception.bottomup import BODY25_LIMBS, N_BODY25
from edge_client.perception.candidates import BottomUpCandidates
from edge_client.sources.base import SourceFrame

SHELF_WIDTH_PX, SHELF_HEIGHT_PX = 1032, 776
SHELF_FIRST_FRAME = 300  # file frame 0
SHELF_FPS = 25.0  # assumed (not stated by the data README)
BODY25_FORMAT = 4


class ShelfFormatError(ValueError):
    """A Shelf detection or calibration file that does not follow the README's format."""


def load_calibration(path: str | Path) -> dict[str, tuple[Intrinsics, Extrinsics]]:
    """calibration.json → {camera id: (Intrinsics, Extrinsics as T_world_camera)}."""
    data = json.loads(Path(path).read_text())
    out: dict[str, tuple[Intrinsics, Extrinsics]] = {}
    for cam, c in data.items():
        K = np.asarray(c["K"], dtype=np.float64).reshape(3, 3)
        T_cw = np.eye(4)
        T_cw[:3, :] = np.asarray(c["RT"], dtype=np.float64).reshape(3, 4)
        w, h = c.get("imgSize", [SHELF_WIDTH_PX, SHELF_HEIGHT_PX])
        intr = Intrinsics(K=K.tolist(), distortion=[], width_px=int(w), height_px=int(h))
        out[str(cam)] = (intr, Extrinsics.from_matrix(invert_rigid(T_cw)))
    return out


def parse_detections(
    path: str | Path, width_px: int = SHELF_WIDTH_PX, height_px: int = SHELF_HEIGHT_PX
) -> list[BottomUpCandidates]:
    """A detection/{cam}.txt file → one BottomUpCandidates per frame (file order).

    Pixels: x·(width−1), y·(height−1) (the README's ×1031, ×775). Raises ShelfFormatError on a
    wrong header or a truncated / over-long file.
    """
    tok = np.array(Path(path).read_text().split(), dtype=np.float64)
    if tok.size < 2 or int(tok[0]) != BODY25_FORMAT:
        raise ShelfFormatError(f"{path}: header must be '4 <nframes>' (BODY25)")
    n_frames = int(tok[1])
    pos = 2
    scale = np.array([width_px - 1, height_px - 1], dtype=np.float64)
    frames: list[BottomUpCandidates] = []
    try:
        for _ in range(n_frames):
            uv, conf, paf = [], [], []
            for _t in range(N_BODY25):
                n = int(tok[pos])
                m = tok[pos + 1: pos + 1 + 3 * n].reshape(3, n)
                if m.shape != (3, n):
                    raise ShelfFormatError(f"{path}: truncated joint block")
                pos += 1 + 3 * n
                uv.append(m[:2].T * scale)
                conf.append(m[2].copy())
            for a, b in BODY25_LIMBS:
                na, nb = len(conf[a]), len(conf[b])
                block = tok[pos: pos + na * nb]
                if block.size != na * nb:
                    raise ShelfFormatError(f"{path}: truncated limb block")
                paf.append(block.reshape(na, nb).copy())
                pos += na * nb
            frames.append(BottomUpCandidates(uv_px=uv, conf=conf, paf=paf, limbs=BODY25_LIMBS))
    except (IndexError, ValueError) as e:
        raise ShelfFormatError(f"{path}: truncated after {len(frames)} frames ({e})") from None
    if pos != tok.size:
        raise ShelfFormatError(f"{path}: {tok.size - pos} numbers left after {n_frames} frames")
    return frames


class ShelfSource:
    """Source protocol over one Shelf camera: frames start_frame..end_frame (inclusive).

    capture_time_s = t0 + (frame − start_frame)/fps, t0 = wall time at the first `frames()` call
    unless given (give all five cameras the same t0 so their capture times line up). With
    realtime, each frame is delivered at its capture time (time.time() clock); otherwise at once.
    """

    def __init__(
        self,
        data_dir: str | Path,
        cam: str | int,
        start_frame: int = SHELF_FIRST_FRAME,
        end_frame: int = 600,
        fps: float = SHELF_FPS,
        realtime: bool = True,
        t0: float | None = None,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.cam = str(cam)
        calib = load_calibration(self.data_dir / "calibration.json")
        if self.cam not in calib:
            raise KeyError(f"camera {self.cam!r} not in calibration.json (has {sorted(calib)})")
        self.intrinsics, extr = calib[self.cam]
        self.extrinsics_guess: Extrinsics | None = extr
        if fps <= 0:
            raise ValueError("fps must be positive")
        self.nominal_rate_hz = float(fps)
        det_path = self.data_dir / "detection" / f"{self.cam}.txt"
        self._frames = parse_detections(det_path, self.intrinsics.width_px, self.intrinsics.height_px)
        last = SHELF_FIRST_FRAME + len(self._frames) - 1
        if not SHELF_FIRST_FRAME <= start_frame <= end_frame <= last:
            raise ValueError(f"frames must satisfy {SHELF_FIRST_FRAME} ≤ start ≤ end ≤ {last}")
        self.start_frame, self.end_frame = start_frame, end_frame
        self.realtime = realtime
        self.t0 = t0
        self._closed = threading.Event()

    def __len__(self) -> int:
        return self.end_frame - self.start_frame + 1

    def capture_time(self, shelf_frame: int) -> float:
        """Capture time (s) of a Shelf frame; requires t0 to be set."""
        if self.t0 is None:
            raise RuntimeError("t0 is set when frames() starts")
        return self.t0 + (shelf_frame - self.start_frame) / self.nominal_rate_hz

    def frames(self) -> Iterator[SourceFrame]:
        if self.t0 is None:
            self.t0 = time.time()
        for k, f in enumerate(range(self.start_frame, self.end_frame + 1)):
            t = self.capture_time(f)
            if self.realtime:
                delay = t - time.time()
                if delay > 0 and self._closed.wait(delay):
                    return
            if self._closed.is_set():
                return
            yield SourceFrame(frame_index=k, capture_time_s=t, payload=self._frames[f - SHELF_FIRST_FRAME],
                              source_frame=f, extra={"camera": self.cam})

    def close(self) -> None:
        self._closed.set()


def from_spec(spec: str, **kwargs: object) -> ShelfSource:
    """`shelf:<dir>:<cam>` → ShelfSource (the directory may itself contain ':')."""
    scheme, sep, rest = spec.partition(":")
    folder, sep2, cam = rest.rpartition(":")
    if scheme != "shelf" or not sep or not sep2 or not folder or not cam:
        raise ValueError(f"{spec!r}: expected shelf:<dir>:<cam>, e.g. shelf:../shared/data/shelf:0")
    return ShelfSource(folder, cam, **kwargs)  # type: ignore[arg-type]


def shelf_projection(intr: Intrinsics, extr: Extrinsics) -> NDArray[np.float64]:
    """3×4 projection K·[R|t] (world → pixels) of a Shelf camera (no distortion)."""
    return intr.K_matrix() @ invert_rigid(extr.matrix())[:3, :]
