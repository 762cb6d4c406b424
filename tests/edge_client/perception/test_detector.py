"""BlazePose person detector: anchors, letterbox, NMS, detections on a real photo."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_client.perception.detector import (
    DETECTOR_SIZE,
    PersonDetector,
    decode,
    letterbox_affine,
    nms,
    reflect_alignment,
    roi_from_alignment,
    square_windows,
    ssd_anchors,
    suppress_same_person,
    to_rgb,
    window_affine,
)

DATA = Path(__file__).resolve().parents[2] / "data"


@pytest.fixture(scope="module")
def detector() -> PersonDetector:
    return PersonDetector()


def test_anchor_count_matches_model_output(detector: PersonDetector) -> None:
    a = ssd_anchors()
    assert a.shape == (2254, 2)
    raw = detector.session.run(None, {detector.input_name: np.zeros((1, 224, 224, 3), np.float32)})[0]
    assert raw.shape == (1, 2254, 13)
    assert a.min() > 0 and a.max() < DETECTOR_SIZE


def test_letterbox_keeps_aspect_and_centres() -> None:
    A = letterbox_affine(640, 480)
    corners = np.array([[-0.5, -0.5], [639.5, 479.5]]) @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(corners[:, 0], [-0.5, 223.5], atol=1e-9)
    np.testing.assert_allclose(corners[:, 1], [27.5, 195.5], atol=1e-9)


def test_nms_drops_overlaps() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], float)
    assert list(nms(boxes, np.array([0.9, 0.95, 0.5]), 0.4)) == [1, 2]


def test_roi_points_from_hips_to_scale_point_upright() -> None:
    roi = roi_from_alignment(np.array([[100.0, 300.0]]), np.array([[100.0, 100.0]]))
    assert roi.angle[0] == pytest.approx(0.0) and roi.side[0] == pytest.approx(500.0)


def test_detects_the_astronaut_face(detector: PersonDetector) -> None:
    det = detector.detect(to_rgb(cv2.imread(str(DATA / "astronaut.jpg"))))
    assert det.n == 1 and det.score[0] > 0.7
    x0, y0, x1, y1 = det.face_box[0]
    # Hand-checked: her face spans about x 165–265, y 60–200 of the 512×512 photo.
    assert 140 < x0 < (x0 + x1) / 2 < x1 < 290 and 40 < y0 < (y0 + y1) / 2 < y1 < 230
    # Hips centre below the shoulders centre (upright).
    assert det.keypoints[0, 0, 1] > det.keypoints[0, 2, 1] > y0


def test_empty_image_has_nobody(detector: PersonDetector) -> None:
    assert detector.detect(np.full((360, 640, 3), 128, np.uint8)).n == 0


def test_square_windows_cover_wide_frames_and_leave_squarish_ones_whole() -> None:
    w = square_windows(1280, 720)
    np.testing.assert_allclose(w, [[0, 0, 720], [560, 0, 720]])
    assert square_windows(720, 1920)[:, 1].tolist() == [0.0, 600.0, 1200.0]
    assert square_windows(640, 480).shape == (0, 3) and square_windows(512, 600).shape == (0, 3)


def test_window_affine_maps_the_window_onto_the_input() -> None:
    A = window_affine(560.0, 0.0, 720.0)
    corners = np.array([[559.5, -0.5], [1279.5, 719.5]]) @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(corners, [[-0.5, -0.5], [223.5, 223.5]], atol=1e-9)


def test_same_person_suppression_keeps_neighbours_and_merges_duplicates() -> None:
    # Two people 400 px apart with radius 350 (their crops overlap a lot) and a duplicate of the
    # first 60 px off.
    centre = np.array([[100.0, 500.0], [500.0, 500.0], [160.0, 500.0]])
    keep = suppress_same_person(centre, np.full(3, 350.0), np.array([0.8, 0.7, 0.9]))
    assert keep.tolist() == [2, 1]


def test_finds_every_person_of_a_wide_three_person_frame(detector: PersonDetector) -> None:
    from smartedge.bench.edge import scene

    det = detector.detect(to_rgb(scene(3)))
    hips_x = np.sort(det.keypoints[:, 0, 0])
    # One detection per copy (cells 0–426, 426–853, 853–1280 px), none twice.
    assert [int(np.sum((hips_x >= a) & (hips_x < a + 426))) for a in (0, 426, 853)] == [1, 1, 1]


def test_blown_up_anchors_are_no_detections() -> None:
    anchors = ssd_anchors()
    raw = np.zeros((anchors.shape[0], 13))
    raw[:, 0] = -10.0
    raw[:, 3:5] = 44.8
    raw[10, 0] = 1.0  # a real detection: logit ~1, 44.8-px face box
    raw[20, [0, 3, 4]] = 6335.2, 0.3, -1.8  # horse.png's anchor: huge logit, negative height
    raw[30, 0] = 500.0  # beyond MediaPipe's ±100 score clipping, box fine
    raw[40, [0, 4]] = 2.0, 0.0  # empty box
    score, box, kp = decode(raw, anchors, 0.5, 0.4)
    assert score.shape == (1,) and abs(score[0] - 1 / (1 + np.exp(-1.0))) < 1e-12
    np.testing.assert_allclose(0.5 * (box[0, :2] + box[0, 2:]), anchors[10])


def test_person_free_horse_has_nobody(detector: PersonDetector) -> None:
    # One anchor of this CC0 silhouette comes out with logit 6335 and a negative box height.
    img = cv2.imread(str(DATA / "horse.png"), cv2.IMREAD_UNCHANGED)
    assert detector.detect(to_rgb(img)).n == 0


def test_reflected_alignment_turns_an_upside_down_body_upright() -> None:
    # Face centred at (100, 100); the detector put the hips above it and the scale point below.
    face = np.array([[80.0, 80.0, 120.0, 120.0]])
    hips, scale_point = reflect_alignment(face, np.array([[100.0, 60.0]]), np.array([[104.0, 130.0]]))
    np.testing.assert_allclose(hips, [[100.0, 140.0]])
    np.testing.assert_allclose(scale_point, [[96.0, 70.0]])
    roi = roi_from_alignment(hips, scale_point)
    assert abs(roi.angle[0]) < np.radians(5)  # upright crop
    assert abs(roi_from_alignment(np.array([[100.0, 60.0]]), np.array([[104.0, 130.0]])).angle[0]) > np.radians(170)
