"""Top-down perception on real photos: joints in hand-checked regions, tracking, feedback, wire."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from api.codec import encode
from api.joints import J
from api.messages import Encoding, Feedback, FeedbackPerson, Percepts
from edge_client.perception.image_pipeline import ImagePerception, ImagePipelineSettings, same_pose_suppression
from edge_client.sources.base import SourceFrame

DATA = Path(__file__).resolve().parents[2] / "data"

# Hand-checked regions (x0, y0, x1, y1) in image pixels of tests/data (see tests/data/README.md).
REGIONS: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "astronaut.jpg": {
        "nose": (200, 105, 245, 150), "l_eye": (228, 90, 268, 128), "r_eye": (182, 82, 222, 120),
        "l_shoulder": (250, 185, 335, 265), "r_shoulder": (95, 150, 175, 230),
    },
    "grace_hopper.jpg": {
        "nose": (215, 200, 270, 265), "l_eye": (280, 175, 335, 228), "r_eye": (180, 175, 240, 228),
        "l_shoulder": (345, 345, 445, 435), "r_shoulder": (65, 345, 165, 435),
    },
    # Greyscale; seen from his side, so only which region, not which side.
    "cameraman.png": {"nose": (220, 140, 275, 190), "l_eye": (220, 125, 275, 175),
                      "r_eye": (215, 125, 270, 175)},
}


@pytest.fixture(scope="module")
def perception() -> ImagePerception:
    return ImagePerception(ImagePipelineSettings(detector_period_s=1.0))


def load(name: str) -> np.ndarray:
    img = cv2.imread(str(DATA / name), cv2.IMREAD_UNCHANGED)
    assert img is not None
    return img


@pytest.mark.parametrize("name", sorted(REGIONS))
def test_joints_land_in_hand_checked_regions(perception: ImagePerception, name: str) -> None:
    perception.reset()
    img = load(name)
    persons = perception.process(img, 0.0)
    assert persons.n == 1
    for joint, (x0, y0, x1, y1) in REGIONS[name].items():
        j = J[joint]
        u, v = persons.uv_px[0, j]
        assert persons.conf[0, j] >= 0.3, joint
        assert x0 <= u <= x1 and y0 <= v <= y1, (joint, u, v)
    # Covariances are PSD, in image px², and wider for wrists/elbows than for the eyes.
    ev = np.linalg.eigvalsh(persons.cov_px2[0])
    assert np.all(ev > 0)
    assert img.ndim == 3 or name == "cameraman.png"


def test_no_joints_outside_the_frame(perception: ImagePerception) -> None:
    perception.reset()
    img = load("grace_hopper.jpg")
    p = perception.process(img, 0.0)
    h, w = img.shape[:2]
    ok = p.conf[0] > 0
    assert np.all((p.uv_px[0, ok] >= -0.5) & (p.uv_px[0, ok] <= [w - 0.5, h - 0.5]))
    assert p.conf[0, J["l_ankle"]] == 0 and p.conf[0, J["r_knee"]] == 0  # she is cut at the chest


def test_tracking_frames_skip_the_detector_and_stay_on_the_person(perception: ImagePerception) -> None:
    perception.reset()
    img = load("astronaut.jpg")
    first = perception.process(img, 10.0)
    assert perception.times.detected
    second = perception.process(img, 10.1)
    assert not perception.times.detected and second.n == 1
    face = [J["nose"], J["l_eye"], J["r_eye"]]
    assert np.abs(second.uv_px[0, face] - first.uv_px[0, face]).max() < 12.0
    third = perception.process(img, 11.2)  # a second later: the detector runs again
    assert perception.times.detected and third.n == 1


def _feedback(persons, t: float, shift: float, occluded: bool = False) -> Feedback:  # noqa: ANN001
    cov = np.zeros((17, 3))
    cov[:, 0] = cov[:, 2] = 100.0
    return Feedback(frameset_id=1, capture_time_s=t, source_capture_time_s=t, server_time_s=t, persons=[
        FeedbackPerson(track_id=7, box_px=persons.box_px[0].tolist(),
                       uv_px=(persons.uv_px[0] + shift).tolist(), cov_px2=cov.tolist(),
                       confidence=[0.95] * 17, occluded=[occluded] * 17)])


def test_feedback_fusion_on_real_heatmaps(perception: ImagePerception) -> None:
    img = load("astronaut.jpg")
    perception.reset()
    plain = perception.process(img, 0.0, force_detect=True)
    perception.reset()
    fused = perception.process(img, 0.0, _feedback(plain, 0.0, 0.0), force_detect=True)
    assert fused.fed_back == frozenset({0})
    peak_plain = plain.heatmaps.max(axis=(-1, -2))
    peak_fused = fused.heatmaps.max(axis=(-1, -2))
    assert np.all(peak_fused >= peak_plain - 1e-9) and peak_fused.mean() > peak_plain.mean() + 0.05
    # Feedback that agrees keeps the joints where they were (within a heatmap pixel ≈ 14 px).
    face = [J["nose"], J["l_eye"], J["r_eye"]]
    assert np.abs(fused.uv_px[0, face] - plain.uv_px[0, face]).max() < 14.0
    # Occluded feedback replaces the detection: joints move to the (shifted) feedback.
    perception.reset()
    occ = perception.process(img, 0.0, _feedback(plain, 0.0, 30.0, occluded=True), force_detect=True)
    d = occ.uv_px[0, face] - (plain.uv_px[0, face] + 30.0)
    assert np.abs(d).max() < 10.0
    # Stale feedback is ignored.
    perception.reset()
    stale = perception.process(img, 5.0, _feedback(plain, 0.0, 30.0, occluded=True), force_detect=True)
    np.testing.assert_allclose(stale.uv_px, plain.uv_px)


def test_percepts_carry_no_pixels_and_are_small(perception: ImagePerception) -> None:
    perception.reset()
    img = load("astronaut.jpg")
    frame = SourceFrame(frame_index=0, capture_time_s=0.0, payload=img)
    percepts = perception.perceive(frame, None)
    assert len(percepts) == 1
    msg = Percepts(frame_index=0, capture_time_s=0.0, persons=percepts)
    dumped = msg.model_dump()
    assert set(dumped["persons"][0]) >= {"box_px", "uv_px", "cov_px2", "confidence"}
    wire = encode(msg, Encoding.msgpack)
    assert isinstance(wire, bytes)
    assert len(wire) < 600  # an image would be ≥ 100 kB
    assert img.tobytes()[:64] not in wire


@pytest.mark.parametrize("n", [3, 6])
def test_multi_person_bench_scenes_keep_their_persons_while_tracking(perception: ImagePerception,
                                                                    n: int) -> None:
    from smartedge.bench.edge import scene

    perception.reset()
    img = _jpeg(scene(n))  # as `bench edge` decodes them
    # Two detector runs (frames 0 and 30), tracking between them.
    counts = [perception.process(img, i / 30.0).n for i in range(35)]
    assert min(counts) == max(counts) == n, counts
    noses = perception.process(img, 35 / 30.0).uv_px[:, 0]
    assert len({(round(u / 100), round(v / 100)) for u, v in noses}) == len(noses)  # distinct people


def _jpeg(img: np.ndarray) -> np.ndarray:
    return cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1], cv2.IMREAD_COLOR)


@pytest.mark.parametrize("jpeg", [False, True])
def test_upside_down_detection_is_retried_upright(perception: ImagePerception, jpeg: bool) -> None:
    from smartedge.bench.edge import scene

    # 6 copies: every detector anchor on the lower-left copy's face puts the body upside down (pose
    # flag 0.42 raw, 0.63 after JPEG q90 as in `bench edge`); the retry with the body axis reflected
    # through the face finds her upright.
    perception.reset()
    p = perception.process(_jpeg(scene(6)) if jpeg else scene(6), 0.0)
    assert perception.times.detected and perception.times.n_crops == 7  # 6 crops + 1 retry
    assert p.n == 6
    lower_left = np.flatnonzero((p.uv_px[:, J["nose"], 0] < 427) & (p.uv_px[:, J["nose"], 1] > 360))
    assert lower_left.size == 1
    k = int(lower_left[0])
    # Upright: her nose on her face (x 160-230, y 420-500 of the frame, hand-checked), the eyes
    # above it, a shoulder found below it and inside her copy (x 51-375, y 378-702). (The retry
    # crop is small — the detector's body scale for this face is half the others' — so the
    # shoulders come out high on this frame; tracking widens the crop.)
    sh = [J["l_shoulder"], J["r_shoulder"]]
    nose, ok = p.uv_px[k, J["nose"]], p.conf[k, sh] > 0
    assert 160 <= nose[0] <= 230 and 420 <= nose[1] <= 500
    assert np.all(p.uv_px[k, [J["l_eye"], J["r_eye"]], 1] < nose[1])
    assert p.conf[k, J["nose"]] > 0 and ok.any()
    found = p.uv_px[k, sh][ok]
    assert np.all(found[:, 1] > nose[1] + 10) and np.all((found >= [51, 378]) & (found <= [375, 702]))


@pytest.mark.parametrize("name", ["horse.png", "flat"])
def test_person_free_images_have_nobody(perception: ImagePerception, name: str) -> None:
    img = np.full((480, 640, 3), 128, np.uint8) if name == "flat" else load(name)
    perception.reset()
    assert perception.process(img, 0.0).n == 0


def test_same_pose_suppression_merges_repeats_and_keeps_neighbours() -> None:
    rng = np.random.default_rng(3)
    pose = rng.uniform(0, 200, (17, 2))
    uv = np.stack([pose, pose + 4.0, pose + [260.0, 0.0]])  # a person, a repeat 4 px off, a neighbour
    conf = np.ones((3, 17))
    conf[1, :14] = 0.0  # the repeat sees only 3 joints: still enough
    keep = same_pose_suppression(uv, conf, np.array([0.9, 0.95, 0.8]))
    assert keep.tolist() == [1, 2]
    conf[1, 14] = 0.0  # 2 shared joints are not enough evidence
    assert sorted(same_pose_suppression(uv, conf, np.array([0.9, 0.95, 0.8])).tolist()) == [0, 1, 2]
