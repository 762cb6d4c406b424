"""Top-down perception on camera images: detect → crop → BlazePose heatmaps → COCO-17 percepts.

Per frame: the person detector runs about once per second (`detector_period_s`); between its runs
each person's crop follows the previous frame's pose (its alignment landmarks 33/34, as MediaPipe's
tracker does). All crops of a frame go through the pose model in one batch. Keypoints come from the
17 COCO channels of the heatmaps (sub-pixel peak, covariance from the heatmap spread), mapped back
to image pixels with each crop's affine — covariance included. Feedback from the backend is fused on
those heatmaps with the shared `feedback_fusion` code before the peaks are taken.

Confidence of a joint = heatmap peak × landmark visibility: BlazePose heatmaps keep a 0.3–0.4 peak
on joints outside the crop (measured on the test photos: the astronaut's out-of-frame knees), which
would pass the 0.30 part threshold; the model's visibility output is what says "not in view".
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.covariance import from_wire as cov_matrix
from api.covariance import to_wire as cov_wire
from api.messages import Feedback, PersonPercept
from edge_client.perception.depth import joint_depths
from edge_client.perception.detector import (
    ROI_SCALE,
    Detections,
    PersonDetector,
    Roi,
    roi_from_alignment,
    suppress_same_person,
    to_rgb,
)
from edge_client.perception.feedback_fusion import (
    JOINT_CONF_THRESHOLD,
    FeedbackSettings,
    feedback_arrays,
    feedback_person_percept,
    fresh_feedback,
    fuse_person_heatmaps,
    make_percept,
    match_feedback,
    render_feedback_heatmaps,
)
from edge_client.perception.heatmap_keypoints import (
    apply_affine,
    heatmap_affines,
    heatmap_covariance,
    invert_affine,
    subpixel_peaks,
    transform_covariance,
)
from edge_client.perception.pose_model import (
    ALIGN_CENTRE,
    ALIGN_SCALE,
    BLAZEPOSE_TO_COCO17,
    CROP_SIZE,
    HEATMAP_SIZE,
    STRIDE,
    PoseModel,
    PoseOutput,
    crop_batch,
    replace_rows,
    roi_affines,
)
from edge_client.sources.base import SourceFrame

DETECTOR_PERIOD_S: Final = 1.0  # reference parameters, "detector rate: once per second"
PRESENCE_THRESHOLD: Final = 0.5  # BlazePose pose flag below this: a new detection is no person
# A tracked crop is kept down to this pose flag (hysteresis, like MediaPipe's separate detection
# and tracking confidences): on a still 3-person bench frame the flag of a tracked person wanders
# 0.38–1.0 from frame to frame, and one dip under 0.5 lost the person until the next detector run.
TRACK_PRESENCE_THRESHOLD: Final = 0.25
MIN_BOX_JOINTS: Final = 2
# Two persons are one when ≥ 3 of their joints coincide within 10 % of the keypoint-box diagonal
# (median). On the 6-copy bench scene the retried (reflected) crop and the tracked crop of the same
# copy gave noses 4 px apart with hips centres 79 px apart (crop sides 295 vs 520 px).
SAME_POSE_FRAC: Final = 0.10
SAME_POSE_MIN_JOINTS: Final = 3
COCO_IDX: Final = np.asarray(BLAZEPOSE_TO_COCO17)

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ImagePipelineSettings:
    """detector_period_s: seconds between detector runs (0 = every frame); conf_threshold: part
    threshold (0.30); presence_threshold / track_presence_threshold: pose flag a fresh detection /
    a tracked crop needs; threads: onnxruntime intra-op threads; model paths default to models/."""

    detector_period_s: float = DETECTOR_PERIOD_S
    conf_threshold: float = JOINT_CONF_THRESHOLD
    presence_threshold: float = PRESENCE_THRESHOLD
    track_presence_threshold: float = TRACK_PRESENCE_THRESHOLD
    threads: int = 1
    feedback: FeedbackSettings = field(default_factory=FeedbackSettings)
    pose_model: Path | None = None
    detector_model: Path | None = None


@dataclass(frozen=True)
class Persons:
    """P persons of one frame, image pixels.

    box_px: (P, 4) x0, y0, x1, y1; score: (P,); uv_px: (P, 17, 2); conf: (P, 17) (0 = below the part
    threshold); cov_px2: (P, 17, 2, 2); heatmaps: (P, 17, 64, 64) after feedback fusion;
    A_img_hm: (P, 2, 3) heatmap px → image px; fed_back: indices of the frame's feedback persons
    that matched a detection (the others may be added as percepts).
    """

    box_px: F64
    score: F64
    uv_px: F64
    conf: F64
    cov_px2: F64
    heatmaps: NDArray[np.float64]
    A_img_hm: F64
    fed_back: frozenset[int] = frozenset()

    @property
    def n(self) -> int:
        return int(self.score.shape[0])


@dataclass
class StageTimes:
    """Milliseconds per stage of the last frame (detect is 0 on tracking frames): wall time, and
    the calling thread's CPU time of the two model stages (onnxruntime with one intra-op thread
    runs in the caller's thread; on a shared machine wall time also counts waiting for a core)."""

    detect: float = 0.0
    crop: float = 0.0
    pose: float = 0.0
    post: float = 0.0
    n_crops: int = 0
    detected: bool = False
    detect_cpu: float = 0.0
    pose_cpu: float = 0.0


def keypoint_boxes(uv_px: F64, conf: F64, fallback: F64, min_joints: int = MIN_BOX_JOINTS) -> F64:
    """Bounds (P, 4) of the confident keypoints (P, 17, 2) / (P, 17); `fallback` (P, 4) where fewer
    than `min_joints` are confident."""
    ok = conf > 0
    big = np.where(ok[..., None], uv_px, np.inf)
    small = np.where(ok[..., None], uv_px, -np.inf)
    box = np.concatenate([big.min(axis=1), small.max(axis=1)], axis=-1)
    return np.where((ok.sum(axis=1) >= min_joints)[:, None], box, fallback)


class ImagePerception:
    """The `Perception` of image sources (payload: an (H, W, 3) BGR or (H, W) grey uint8 image)."""

    def __init__(self, settings: ImagePipelineSettings | None = None) -> None:
        self.settings = settings or ImagePipelineSettings()
        self.detector = PersonDetector(self.settings.detector_model, self.settings.threads)
        self.pose = PoseModel(self.settings.pose_model, self.settings.threads)
        self.tracks: Roi | None = None
        self.last_detect_s = -np.inf
        self.times = StageTimes()

    def reset(self) -> None:
        """Forget the tracked crops (the next frame runs the detector)."""
        self.tracks, self.last_detect_s = None, -np.inf

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]:
        """Percepts of one frame; an RGB-D source's aligned depth (`frame.extra["depth_mm"]`, (H, W)
        mm) adds per-joint depth and σ (edge_client/perception/depth.py)."""
        persons = self.process(np.asarray(frame.payload), frame.capture_time_s, feedback)
        out = [make_percept(persons.box_px[i], float(persons.score[i]), persons.uv_px[i],
                            persons.conf[i], cov_wire(persons.cov_px2[i])) for i in range(persons.n)]
        depth_mm = frame.extra.get("depth_mm")
        if depth_mm is not None and persons.n:
            z, sz = joint_depths(depth_mm, persons.uv_px, persons.conf)
            z, sz = np.clip(z, 0.0, 100.0), np.clip(sz, 0.0, 100.0)
            out = [p.model_copy(update={"depth_m": z[i].tolist(), "depth_sigma_m": sz[i].tolist()})
                   for i, p in enumerate(out)]
        return out + self._unmatched_feedback(persons.fed_back, frame.capture_time_s, feedback)

    def process(self, image: NDArray[np.uint8], capture_time_s: float, feedback: Feedback | None = None,
                force_detect: bool = False) -> Persons:
        """Persons in one image; updates the tracked crops. Stage times land in `self.times`."""
        t0, c0 = time.perf_counter(), time.thread_time()
        rgb = to_rgb(image)
        times = StageTimes()
        due = capture_time_s - self.last_detect_s >= self.settings.detector_period_s
        rois = self.tracks
        n_old = 0 if rois is None else rois.n
        tracked, det_index = np.ones(n_old, dtype=bool), np.full(n_old, -1)
        det: Detections | None = None
        if force_detect or due or rois is None or rois.n == 0:
            det = self.detector.detect(rgb)
            rois, tracked, det_index = self._merge(self.detector.rois(det), det, self.tracks)
            self.last_detect_s = capture_time_s
            times.detected = True
        t1, c1 = time.perf_counter(), time.thread_time()
        A_img_crop = roi_affines(rois.centre, rois.side, rois.angle)
        crops = crop_batch(rgb, A_img_crop)
        t2, c2 = time.perf_counter(), time.thread_time()
        out = self.pose.run(crops)
        n_crops = rois.n
        if det is not None:
            out, A_img_crop, n_retried = self._retry_reflected(rgb, out, A_img_crop, det, det_index)
            n_crops += n_retried
        t4, c4 = time.perf_counter(), time.thread_time()
        persons, next_rois = self._keypoints(out, A_img_crop, tracked, rgb.shape[:2], capture_time_s,
                                             feedback)
        self.tracks = next_rois
        t5 = time.perf_counter()
        # A retry's crop and pose run count in the pose stage (and in n_crops).
        times.detect, times.crop = (t1 - t0) * 1e3, (t2 - t1) * 1e3
        times.pose, times.post, times.n_crops = (t4 - t2) * 1e3, (t5 - t4) * 1e3, n_crops
        times.detect_cpu, times.pose_cpu = (c1 - c0) * 1e3, (c4 - c2) * 1e3
        self.times = times
        return persons

    def _retry_reflected(self, rgb: NDArray[np.uint8], out: PoseOutput, A_img_crop: F64,
                         det: Detections, det_index: NDArray[np.int64]) -> tuple[PoseOutput, F64, int]:
        """Fresh detections whose crop fails the pose flag, or whose body axis points down in the
        image, get one more crop with the axis reflected through the face (`reflect_alignment`: the
        detector can predict a person upside down); the crop with the higher pose flag is kept
        (a person who really is upside down keeps the first). Tracked crops are not retried.
        Returns the pose output, the crop affines and the number of retried crops.

        Both triggers are needed: on the 6-copy bench scene the upside-down crop of the lower-left
        copy has pose flag 0.42 on the raw frame but 0.63 after the JPEG round trip, where it
        passed and was then lost by the tracker; its reflected crop has 0.90 / 0.82."""
        down = A_img_crop[:, 1, 1] < 0  # the crop's +y (down, feet-ward) points up in the image
        redo = np.flatnonzero((det_index >= 0) & ((out.presence < self.settings.presence_threshold) | down))
        if redo.size == 0:
            return out, A_img_crop, 0
        alt = self.detector.reflected_rois(det)
        i = det_index[redo]
        A_alt = roi_affines(alt.centre[i], alt.side[i], alt.angle[i])
        out_alt = self.pose.run(crop_batch(rgb, A_alt))
        better = out_alt.presence > out.presence[redo]
        rows = redo[better]
        A_img_crop = A_img_crop.copy()
        A_img_crop[rows] = A_alt[better]
        return replace_rows(out, rows, out_alt, better), A_img_crop, int(redo.size)

    def _merge(self, new: Roi, det: Detections, old: Roi | None
               ) -> tuple[Roi, NDArray[np.bool_], NDArray[np.int64]]:
        """Detections plus the tracked crops no detection duplicates (persons the detector missed);
        returns the crops, which of them are tracked ones, and each crop's detection index (−1 for
        a tracked crop)."""
        if old is None or old.n == 0:
            return new, np.zeros(new.n, dtype=bool), np.arange(new.n)
        cat = Roi(np.concatenate([new.centre, old.centre]), np.concatenate([new.side, old.side]),
                  np.concatenate([new.angle, old.angle]))
        # Fresh detections win ties: tracked crops rank below any detection.
        score = np.concatenate([det.score + 1.0, np.full(old.n, 0.5)])
        keep = np.sort(_dedupe(cat, score))
        tracked = keep >= new.n
        return (Roi(cat.centre[keep], cat.side[keep], cat.angle[keep]), tracked,
                np.where(tracked, -1, keep))

    def _keypoints(self, out: PoseOutput, A_img_crop: F64, tracked: NDArray[np.bool_],
                   image_hw: tuple[int, int], capture_time_s: float,
                   feedback: Feedback | None) -> tuple[Persons, Roi]:
        s = self.settings
        need = np.where(tracked, s.track_presence_threshold, s.presence_threshold)
        keep = np.flatnonzero(out.presence >= need)
        A_img_crop = A_img_crop[keep]
        A_img_hm = heatmap_affines(A_img_crop, STRIDE)
        H = out.heatmaps[keep][:, COCO_IDX].astype(np.float64)  # (P, 17, 64, 64)
        vis = out.visibility[keep][:, COCO_IDX]
        roi_box = Roi(*_roi_params(A_img_crop)).box()

        def joints(H: NDArray[np.float64]) -> tuple[F64, F64, F64]:
            uv_hm, peak = subpixel_peaks(H)
            uv = apply_affine(A_img_hm, uv_hm)
            conf = np.clip(peak, 0.0, 1.0) * vis
            # A peak outside the frame is the model's guess, not a measurement of this camera.
            inside = np.all((uv >= -0.5) & (uv <= np.array(image_hw[::-1]) - 0.5), axis=-1)
            return uv_hm, uv, np.where((conf >= s.conf_threshold) & inside, conf, 0.0)

        uv_hm, uv, conf = joints(H)
        fed_back: frozenset[int] = frozenset()
        if feedback is not None:
            # Feedback boxes are keypoint bounds, so match them against the detections' own.
            H, fed_back = self._fuse_feedback(H, A_img_hm, keypoint_boxes(uv, conf, roi_box),
                                              capture_time_s, feedback)
            if fed_back:
                uv_hm, uv, conf = joints(H)
        cov = transform_covariance(A_img_hm, heatmap_covariance(H, uv_hm))
        box = keypoint_boxes(uv, conf, roi_box)
        score = out.presence[keep]
        lm_img = apply_affine(A_img_crop, out.landmarks_crop[keep])
        nxt = roi_from_alignment(lm_img[:, ALIGN_CENTRE], lm_img[:, ALIGN_SCALE])
        # Two crops that converged on one person: keep the more confident. Crops of different
        # sizes on one person can place its hips apart (their alignment landmarks differ), so
        # persons whose joints coincide are merged as well.
        rank = score + conf.mean(axis=1)
        order = np.sort(_dedupe(nxt, rank))
        order = np.sort(order[same_pose_suppression(uv[order], conf[order], rank[order])])
        persons = Persons(box[order], score[order], uv[order], conf[order], cov[order], H[order],
                          A_img_hm[order], fed_back)
        return persons, Roi(nxt.centre[order], nxt.side[order], nxt.angle[order])

    def _fuse_feedback(self, H: NDArray[np.float64], A_img_hm: F64, boxes: F64, capture_time_s: float,
                       feedback: Feedback | None) -> tuple[NDArray[np.float64], frozenset[int]]:
        """Fuse matched feedback persons into the detection heatmaps (P, 17, 64, 64), heatmap frame.

        Feedback joints and covariances (image px) go into each crop's heatmap frame through the
        inverse of its affine, so the feedback Gaussian's floor and cap stay in heatmap pixels.
        Returns the fused heatmaps and the indices of the feedback persons that matched.
        """
        fb_persons = fresh_feedback(feedback, capture_time_s, self.settings.feedback)
        if not fb_persons or H.shape[0] == 0:
            return H, frozenset()
        fb = feedback_arrays(fb_persons)
        pairs = match_feedback(boxes, fb.box_px, self.settings.feedback.min_iou)
        matched = frozenset(int(f) for f in pairs[:, 1])
        if pairs.shape[0] == 0:
            return H, matched
        H = H.copy()
        A_hm_img = invert_affine(A_img_hm[pairs[:, 0]])
        uv_hm = apply_affine(A_hm_img, fb.uv_px[pairs[:, 1]])
        c = fb.cov_px2[pairs[:, 1]]
        cov_hm = cov_wire(transform_covariance(A_hm_img, cov_matrix(c)))
        fs = self.settings.feedback
        for k, (d, f) in enumerate(pairs):
            H_fb = render_feedback_heatmaps(uv_hm[k], cov_hm[k], (HEATMAP_SIZE, HEATMAP_SIZE),
                                            fs.floor_hm_px2, fs.sigma_cap_hm_px, valid=fb.valid[f])
            H[d] = fuse_person_heatmaps(H[d], H_fb, fb.conf[f], fb.occluded[f], fs)
        return H, matched

    def _unmatched_feedback(self, matched: frozenset[int], capture_time_s: float,
                            feedback: Feedback | None) -> list[PersonPercept]:
        """Percepts for the feedback persons no detection matched (`add_unmatched`)."""
        fs = self.settings.feedback
        fb_persons = fresh_feedback(feedback, capture_time_s, fs)
        if not fb_persons or not fs.add_unmatched:
            return []
        fb = feedback_arrays(fb_persons)
        extra = [feedback_person_percept(fb, p, fs, self.settings.conf_threshold)
                 for p in range(fb.n) if p not in matched]
        return [e for e in extra if e is not None]


def same_pose_suppression(uv_px: F64, conf: F64, score: F64, frac: float = SAME_POSE_FRAC,
                          min_joints: int = SAME_POSE_MIN_JOINTS) -> NDArray[np.int64]:
    """Greedy removal of persons that repeat another's pose; kept indices, best first.

    uv_px: (P, 17, 2), conf: (P, 17) (0 = not detected), score: (P,). A person is dropped when at
    least `min_joints` joints are confident in both it and a kept person and their median distance
    is below `frac` × the smaller of the two keypoint-box diagonals. Two people never share their
    joints; two crops on one person do.
    """
    ok = conf > 0
    lo = np.where(ok[..., None], uv_px, np.inf).min(axis=1)
    hi = np.where(ok[..., None], uv_px, -np.inf).max(axis=1)
    diag = np.where(ok.sum(axis=1) > 1, np.hypot(*(hi - lo).T), 0.0)
    # All pairs at once: distances of the joints confident in both, the rest +inf, sorted, so the
    # median of the n shared ones sits at (n − 1) / 2.
    both = ok[:, None] & ok[None]  # (P, P, 17)
    d = np.where(both, np.linalg.norm(uv_px[:, None] - uv_px[None], axis=-1), np.inf)
    d.sort(axis=-1)
    n = both.sum(axis=-1)
    lo_i, hi_i = np.maximum(n - 1, 0) // 2, np.maximum(n, 1) // 2
    med = 0.5 * (np.take_along_axis(d, lo_i[..., None], -1) + np.take_along_axis(d, hi_i[..., None], -1))[..., 0]
    same = (n >= min_joints) & (med < frac * np.minimum(diag[:, None], diag[None]))
    order = np.argsort(-score, kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        order = order[1:][~same[i, order[1:]]]
    return np.asarray(keep, dtype=np.int64)


def _dedupe(rois: Roi, score: F64) -> NDArray[np.int64]:
    """Indices of `rois` left after merging crops on one person (hips-centre distance, see
    `suppress_same_person`; the body radius is side / (2 · ROI_SCALE))."""
    return suppress_same_person(rois.centre, rois.side / (2.0 * ROI_SCALE), score)


def _roi_params(A_img_crop: F64) -> tuple[F64, F64, F64]:
    """(centre (N, 2), side (N,), angle (N,)) of square crops from their affines (inverse of
    `roi_affines`)."""
    L = A_img_crop[:, :, :2]
    scale = np.hypot(L[:, 0, 0], L[:, 1, 0])
    angle = np.arctan2(L[:, 1, 0], L[:, 0, 0])
    centre = apply_affine(A_img_crop, np.full((A_img_crop.shape[0], 1, 2), 0.5 * (CROP_SIZE - 1)))[:, 0]
    return centre, scale * CROP_SIZE, angle

