"""Person detection with MediaPipe's BlazePose detector (ONNX, Apache-2.0; see models/README.md).

The detector is an SSD over a 224×224 letterboxed RGB image in [−1, 1]. Its output `person`
(N, 2254, 13) holds per anchor: the score logit, then the box (cx, cy, w, h) and four alignment
points (x, y), all in input pixels relative to the anchor centre. The box is the *face*; the
alignment points are 0 hips centre, 1 full-body scale point, 2 shoulders centre, 3 upper-body scale
point. Like MediaPipe (pose_detection_to_roi), a detection becomes a rotated square region of
interest (ROI): centre on the hips, side 2·|p1 − p0|, rotated so that hips → scale point points up,
enlarged 1.25×; the pose model runs on that crop.

All outputs of this module are in *image* pixels of the frame handed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import cv2
import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from edge_client.perception.pose_model import MODELS_DIR, make_session

DETECTOR_FILE: Final = "blazepose-detector.onnx"
DETECTOR_SIZE: Final = 224
# MediaPipe pose_detection.pbtxt SSD anchors: 5 layers, strides 8, 16, 32, 32, 32, 2 anchors per
# layer and cell (aspect 1 + interpolated), fixed anchor size → 2254 anchors.
ANCHOR_STRIDES: Final = (8, 16, 32, 32, 32)
DETECTION_THRESHOLD: Final = 0.5  # reference parameters, "detection threshold 0.5"
NMS_IOU: Final = 0.40  # reference parameters, "NMS IoU 0.40"
ROI_SCALE: Final = 1.25  # reference parameters: crops 1.25× the box (MediaPipe's RectTransformation)
MAX_PERSONS: Final = 16
# MediaPipe's pose detector clips raw score logits to ±100 (score_clipping_thresh). Real detections
# here have logits ≤ 2.2 and 44.8-px face boxes; on a few textureless or text images (scikit-image's
# page, moon, grass, horse) single anchors blow up to logits of 500–25 000 with negative box heights,
# and page.png came out as two "persons" with pose flags 0.95. An anchor whose logit lies beyond the
# clipping range or whose face box is empty is a numerical blow-up, not a detection.
SCORE_CLIP: Final = 100.0
# Two detections (or crops) are one person when their hips centres are closer than this fraction
# of the smaller body radius |scale point − hips| (hips to above the head; people standing
# shoulder to shoulder are ~0.6 radii apart).
SAME_PERSON_FRAC: Final = 0.5
# Frames at least this elongated are searched in square windows (`square_windows`); squarer ones
# (4:3, portraits) are letterboxed whole — windowing a 512×600 portrait lost Grace Hopper's
# detection, whose body spans both windows.
WINDOW_MIN_ASPECT: Final = 1.5

F64 = NDArray[np.float64]


def ssd_anchors(size: int = DETECTOR_SIZE, strides: tuple[int, ...] = ANCHOR_STRIDES) -> F64:
    """Anchor centres (A, 2) as x, y in input pixels, in the model's output order.

    Consecutive layers with the same stride share one grid (MediaPipe's SsdAnchorsCalculator), each
    adding 2 anchors per cell; anchors of a cell are contiguous, cells in row-major order.
    """
    out = []
    i = 0
    while i < len(strides):
        j = i
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
        n = size // strides[i]
        ys, xs = np.mgrid[0:n, 0:n]
        centres = (np.stack([xs.ravel(), ys.ravel()], -1) + 0.5) * (size / n)
        out.append(np.repeat(centres, 2 * (j - i), axis=0))
        i = j
    return np.concatenate(out).astype(np.float64)


@dataclass(frozen=True)
class Detections:
    """D person detections, image pixels.

    score: (D,) in [0, 1]; face_box: (D, 4) x0, y0, x1, y1; keypoints: (D, 4, 2) alignment points
    (hips centre, body scale point, shoulders centre, upper-body scale point).
    """

    score: F64
    face_box: F64
    keypoints: F64

    @property
    def n(self) -> int:
        return int(self.score.shape[0])


@dataclass(frozen=True)
class Roi:
    """R rotated square regions in image pixels: centre (R, 2), side (R,), angle (R,) radians.

    angle rotates the crop's axes into the image's (counter-clockwise in the image as displayed,
    y down): a crop pixel offset d maps to R(angle) d in the image.
    """

    centre: F64
    side: F64
    angle: F64

    @property
    def n(self) -> int:
        return int(self.side.shape[0])

    def box(self) -> F64:
        """Axis-aligned bounds (R, 4) x0, y0, x1, y1 of the rotated squares."""
        half = 0.5 * self.side * (np.abs(np.cos(self.angle)) + np.abs(np.sin(self.angle)))
        return np.stack([self.centre[:, 0] - half, self.centre[:, 1] - half,
                         self.centre[:, 0] + half, self.centre[:, 1] + half], axis=-1)


def letterbox_affine(width: int, height: int, size: int = DETECTOR_SIZE) -> F64:
    """2×3 affine image → size×size letterbox (aspect kept, centred, black padding)."""
    s = size / max(width, height)
    return np.array([[s, 0.0, 0.5 * (size - s * width) + 0.5 * s - 0.5],
                     [0.0, s, 0.5 * (size - s * height) + 0.5 * s - 0.5]])


def square_windows(width: int, height: int) -> F64:
    """Square detector windows (K, 3) as x0, y0, side (image px) covering a width × height image.

    The detector sees a 224-px square: letterboxing a 16:9 frame would leave a person ~0.56 of the
    input height, below the scale MediaPipe's short-range detector was trained for (people
    filling much of the frame). Windows of side min(W, H), evenly spread along the long axis with
    overlap (K = ⌈long / short⌉; one window for a square image), keep the full frame resolution of
    the short side. All windows go through the model in one batch. Frames less elongated than
    WINDOW_MIN_ASPECT get no windows (an empty (0, 3) array): the caller letterboxes them whole.
    """
    side = min(width, height)
    long_ = max(width, height)
    if long_ < WINDOW_MIN_ASPECT * side:
        return np.zeros((0, 3))
    k = -(-long_ // side)
    starts = np.linspace(0.0, long_ - side, k) if k > 1 else np.zeros(1)
    x0, y0 = (starts, np.zeros(k)) if width >= height else (np.zeros(k), starts)
    return np.stack([x0, y0, np.full(k, float(side))], axis=-1)


def window_affine(x0: float, y0: float, side: float, size: int = DETECTOR_SIZE) -> F64:
    """2×3 affine image px → detector input px for the square window at (x0, y0) of `side` px."""
    A = letterbox_affine(int(side), int(side), size)
    A[:, 2] -= A[:, :2] @ np.array([x0, y0])
    return A


def suppress_same_person(centre: F64, radius: F64, score: F64,
                         frac: float = SAME_PERSON_FRAC) -> NDArray[np.int64]:
    """Greedy duplicate removal by body position; kept indices, best first.

    centre: (D, 2) hips centres, image px; radius: (D,) body radii |scale point − hips|; score: (D,).
    A candidate is dropped when its centre lies within frac · min(r_kept, r_candidate) of a kept
    one. Unlike box IoU this keeps side-by-side people whose (large, upper-body-portrait) crops
    overlap, and still merges two crops that converged on one person.
    """
    order = np.argsort(-score, kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        d = np.hypot(*(centre[rest] - centre[i]).T)
        order = rest[d >= frac * np.minimum(radius[rest], radius[i])]
    return np.asarray(keep, dtype=np.int64)


def to_rgb(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """BGR (H, W, 3), BGRA (H, W, 4) or grey (H, W) / (H, W, 1) uint8 → RGB (H, W, 3)."""
    if image.ndim == 2 or image.shape[2] == 1:
        return cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def nms(boxes: F64, scores: F64, iou: float) -> NDArray[np.int64]:
    """Greedy non-maximum suppression; boxes (D, 4), scores (D,) → kept indices, best first."""
    order = np.argsort(-scores)
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        lo = np.maximum(boxes[i, :2], boxes[rest, :2])
        hi = np.minimum(boxes[i, 2:], boxes[rest, 2:])
        inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
        area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        union = area[i] + area[rest] - inter
        order = rest[inter <= iou * np.maximum(union, 1e-12)]
    return np.asarray(keep, dtype=np.int64)


def decode(raw: F64, anchors: F64, threshold: float, iou: float) -> tuple[F64, F64, F64]:
    """Raw output (A, 13) → kept (score (D,), face box (D, 4), keypoints (D, 4, 2)) in input px.

    Anchors with a logit beyond ±SCORE_CLIP, a non-positive box width or height, or non-finite
    values are dropped before the threshold (numerical blow-ups, see SCORE_CLIP).
    """
    valid = (np.abs(raw[:, 0]) <= SCORE_CLIP) & (raw[:, 3] > 0) & (raw[:, 4] > 0) & np.isfinite(raw).all(axis=1)
    with np.errstate(over="ignore"):
        score = 1.0 / (1.0 + np.exp(-np.clip(raw[:, 0], -80.0, 80.0)))
    sel = np.flatnonzero(valid & (score >= threshold))
    r, a = raw[sel], anchors[sel]
    cx, cy = r[:, 1] + a[:, 0], r[:, 2] + a[:, 1]
    box = np.stack([cx - 0.5 * r[:, 3], cy - 0.5 * r[:, 4], cx + 0.5 * r[:, 3], cy + 0.5 * r[:, 4]], -1)
    kp = r[:, 5:13].reshape(-1, 4, 2) + a[:, None, :]
    keep = nms(box, score[sel], iou)[:MAX_PERSONS]
    return score[sel][keep], box[keep], kp[keep]


def roi_from_alignment(centre: F64, scale_point: F64, scale: float = ROI_SCALE) -> Roi:
    """Rotated square ROIs from alignment point pairs (R, 2) each, image pixels.

    Side = 2·|scale_point − centre|·scale; the angle turns the crop so that centre → scale_point
    points up (−y) in the crop (MediaPipe's AlignmentPointsRectsCalculator, target angle 90°).
    """
    d = scale_point - centre
    angle = np.arctan2(d[:, 1], d[:, 0]) + 0.5 * np.pi
    side = 2.0 * np.hypot(d[:, 0], d[:, 1]) * scale
    return Roi(centre=centre.astype(np.float64), side=side, angle=angle)


class PersonDetector:
    """The BlazePose person detector on one image at a time."""

    def __init__(self, model_path: Path | None = None, threads: int = 1,
                 threshold: float = DETECTION_THRESHOLD, nms_iou: float = NMS_IOU,
                 windows: bool = True) -> None:
        self.session: ort.InferenceSession = make_session(model_path or MODELS_DIR / DETECTOR_FILE, threads)
        self.input_name = self.session.get_inputs()[0].name
        self.anchors = ssd_anchors()
        self.threshold = threshold
        self.nms_iou = nms_iou
        self.windows = windows

    def detect(self, rgb: NDArray[np.uint8]) -> Detections:
        """Persons in an RGB image (H, W, 3) uint8; results in image pixels.

        With `windows`, the model runs on the `square_windows` of the image in one batch, else on
        the whole image letterboxed; detections of one person from overlapping windows are merged
        by `suppress_same_person`.
        """
        h, w = rgb.shape[:2]
        wins = square_windows(w, h) if self.windows else np.zeros((0, 3))
        affines = [window_affine(*win) for win in wins] or [letterbox_affine(w, h)]
        inp = np.empty((len(affines), DETECTOR_SIZE, DETECTOR_SIZE, 3), np.float32)
        for k, A in enumerate(affines):
            x = cv2.warpAffine(rgb, A, (DETECTOR_SIZE, DETECTOR_SIZE), flags=cv2.INTER_LINEAR)
            np.multiply(x, 1.0 / 127.5, out=inp[k], casting="unsafe")
        inp -= 1.0
        raw = self.session.run(None, {self.input_name: inp})[0].astype(np.float64)
        scores, boxes, kps = [], [], []
        for k, A in enumerate(affines):
            score, box, kp = decode(raw[k], self.anchors, self.threshold, self.nms_iou)
            # MediaPipe's outputs are corner-origin pixels of the input; ours are centre-origin.
            box, kp = box - 0.5, kp - 0.5
            s, t = A[0, 0], A[:, 2]
            scores.append(score)
            boxes.append((box - np.tile(t, 2)) / s)
            kps.append((kp - t) / s)
        score, box, kp = np.concatenate(scores), np.concatenate(boxes), np.concatenate(kps)
        if len(affines) > 1:
            keep = suppress_same_person(kp[:, 0], np.hypot(*(kp[:, 1] - kp[:, 0]).T), score)[:MAX_PERSONS]
            score, box, kp = score[keep], box[keep], kp[keep]
        return Detections(score=score, face_box=box, keypoints=kp)

    def rois(self, det: Detections) -> Roi:
        """The pose crops of detections (hips centre → body scale point)."""
        return roi_from_alignment(det.keypoints[:, 0], det.keypoints[:, 1])

    def reflected_rois(self, det: Detections) -> Roi:
        """The crops of detections with the body axis turned the other way (`reflect_alignment`)."""
        centre, scale_point = reflect_alignment(det.face_box, det.keypoints[:, 0], det.keypoints[:, 1])
        return roi_from_alignment(centre, scale_point)


def reflect_alignment(face_box: F64, centre: F64, scale_point: F64) -> tuple[F64, F64]:
    """Alignment points (D, 2) each reflected through the face-box (D, 4) centre.

    The SSD anchors on the face; the body axis it predicts from there can come out upside down.
    Measured on the 6-copy `bench edge` scene: every anchor on the lower-left copy's face put the
    hips 81 px *above* the face (into the copy above), a crop with pose flag 0.42; reflected
    through the face, the crop holds the upright person (pose flag 0.90).
    """
    f = 0.5 * (face_box[:, :2] + face_box[:, 2:])
    return 2.0 * f - centre, 2.0 * f - scale_point
