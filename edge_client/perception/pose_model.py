"""BlazePose landmark model (ONNX) on a batch of rotated square person crops.

Input `input_1` (N, 256, 256, 3) RGB in [0, 1]; outputs `activation_heatmap` (N, 64, 64, 39)
(after the sigmoid; stride 4), `ld_3d` (N, 195) = 39 × (x, y, z, visibility, presence) in crop
pixels, `output_poseflag` (N, 1) (a person is in the crop). The shipped graph is pruned to these
three outputs (models/build.sh): onnxruntime runs every node whatever outputs are requested, and
the segmentation decoder was ~60 % of the time. Landmarks 0–32 are MediaPipe's body
landmarks, 33/34 its alignment points (hips centre, body scale point) that the tracker uses for
the next frame's crop. COCO-17 takes BlazePose landmarks [0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16,
23, 24, 25, 26, 27, 28] (models/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import cv2
import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

MODELS_DIR: Final = Path(__file__).resolve().parents[2] / "models"
POSE_FILE: Final = "blazepose-lite.onnx"
CROP_SIZE: Final = 256
HEATMAP_SIZE: Final = 64
STRIDE: Final = CROP_SIZE / HEATMAP_SIZE  # crop pixels per heatmap pixel
N_LANDMARKS: Final = 39
BLAZEPOSE_TO_COCO17: Final = (0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28)
ALIGN_CENTRE, ALIGN_SCALE = 33, 34

F64 = NDArray[np.float64]


def make_session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """A CPU onnxruntime session with `threads` intra-op threads (1 = one core, as on a sensor)."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"model {path} not found (models/ ships it; models/build.sh rebuilds it)")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def roi_affines(centre: F64, side: F64, angle: F64, size: int = CROP_SIZE) -> F64:
    """Affines A_img_crop (R, 2, 3): crop pixels → image pixels for rotated square ROIs.

    centre: (R, 2) image px; side: (R,) image px; angle: (R,) radians. The crop centre
    ((size − 1)/2, (size − 1)/2) lands on `centre`; one crop pixel is side/size image pixels.
    """
    s = side / size
    c, sn = np.cos(angle) * s, np.sin(angle) * s
    L = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)  # (R, 2, 2)
    mid = np.full(2, 0.5 * (size - 1))
    t = centre - L @ mid
    return np.concatenate([L, t[..., None]], axis=-1)


def crop_batch(rgb: NDArray[np.uint8], A_img_crop: F64, size: int = CROP_SIZE) -> NDArray[np.float32]:
    """Warp every ROI of an RGB image (H, W, 3) into one model batch (R, size, size, 3) in [0, 1]."""
    out = np.empty((A_img_crop.shape[0], size, size, 3), dtype=np.float32)
    for i, A in enumerate(A_img_crop):
        # WARP_INVERSE_MAP: A maps destination (crop) to source (image), exactly our A_img_crop.
        crop = cv2.warpAffine(rgb, A, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        np.multiply(crop, 1.0 / 255.0, out=out[i], casting="unsafe")
    return out


@dataclass(frozen=True)
class PoseOutput:
    """Model output for N crops (crop / heatmap frames).

    heatmaps: (N, 39, 64, 64) channel-first; landmarks_crop: (N, 39, 2) x, y in crop px
    (centre-origin); visibility: (N, 39) in [0, 1] (sigmoid of the model's visibility logit: is the
    landmark inside the crop and unoccluded); presence: (N,) pose flag in [0, 1].
    """

    heatmaps: NDArray[np.float32]
    landmarks_crop: F64
    visibility: F64
    presence: F64


def replace_rows(out: PoseOutput, rows: NDArray[np.int64], other: PoseOutput,
                 pick: NDArray[np.bool_]) -> PoseOutput:
    """`out` with its crops `rows` replaced by the crops of `other` selected by the mask `pick`."""
    def put(a: NDArray[np.generic], b: NDArray[np.generic]) -> NDArray[np.generic]:
        a = a.copy()
        a[rows] = b[pick]
        return a
    return PoseOutput(heatmaps=put(out.heatmaps, other.heatmaps),
                      landmarks_crop=put(out.landmarks_crop, other.landmarks_crop),
                      visibility=put(out.visibility, other.visibility),
                      presence=put(out.presence, other.presence))


class PoseModel:
    """BlazePose lite (or full) landmark model; one `run` per frame over all its crops."""

    def __init__(self, model_path: Path | None = None, threads: int = 1) -> None:
        self.session = make_session(model_path or MODELS_DIR / POSE_FILE, threads)
        self.input_name = self.session.get_inputs()[0].name
        self.outputs = ["activation_heatmap", "ld_3d", "output_poseflag"]

    def run(self, crops: NDArray[np.float32]) -> PoseOutput:
        """crops: (N, 256, 256, 3) float32 RGB in [0, 1] → PoseOutput (N may be 0)."""
        n = crops.shape[0]
        if n == 0:
            return PoseOutput(np.zeros((0, N_LANDMARKS, HEATMAP_SIZE, HEATMAP_SIZE), np.float32),
                              np.zeros((0, N_LANDMARKS, 2)), np.zeros((0, N_LANDMARKS)), np.zeros(0))
        hm, ld, flag = self.session.run(self.outputs, {self.input_name: crops})
        heatmaps = np.ascontiguousarray(np.transpose(hm, (0, 3, 1, 2)))
        ld5 = ld.reshape(n, N_LANDMARKS, 5).astype(np.float64)
        lm = ld5[..., :2] - 0.5  # corner-origin input pixels → centre-origin
        vis = 1.0 / (1.0 + np.exp(-np.clip(ld5[..., 3], -80.0, 80.0)))
        return PoseOutput(heatmaps=heatmaps, landmarks_crop=lm, visibility=vis,
                          presence=flag.reshape(n).astype(np.float64))
