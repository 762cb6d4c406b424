"""Every socket message round-trips in every encoding; bad values are refused by name."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from api.camera import Extrinsics, Intrinsics
from api.codec import DecodeError, decode, encode
from api.messages import (
    ALL_MESSAGES,
    Bye,
    Encoding,
    Error,
    ErrorCode,
    Feedback,
    FeedbackGains,
    FeedbackPerson,
    Hello,
    HelloAck,
    Notice,
    Percepts,
    PersonPercept,
    SemanticCloud,
    SensorStatus,
)

RNG = np.random.default_rng(0)


def _intrinsics() -> Intrinsics:
    return Intrinsics(K=[[520.0, 0, 320.0], [0, 521.0, 240.0], [0, 0, 1]],
                      distortion=[-0.05, 0.06, 0.0002, -0.0007, -0.02], width_px=640, height_px=480)


def _person(depth: bool = False) -> PersonPercept:
    uv = RNG.uniform(0, 600, (17, 2))
    var = RNG.uniform(1, 30, (17, 2))
    xy = 0.3 * np.sqrt(var[:, 0] * var[:, 1])
    return PersonPercept(
        box_px=[10.0, 20.0, 300.5, 410.25], score=0.8,
        uv_px=uv.tolist(), confidence=RNG.uniform(0, 1, 17).round(2).tolist(),
        cov_px2=np.stack([var[:, 0], xy, var[:, 1]], 1).tolist(),
        depth_m=RNG.uniform(1, 5, 17).tolist() if depth else None,
        depth_sigma_m=RNG.uniform(0.01, 0.1, 17).tolist() if depth else None,
        local_track_id=3,
    )


def _fb_person() -> FeedbackPerson:
    return FeedbackPerson(
        track_id=7, box_px=[1.0, 2.0, 3.0, 4.0], uv_px=RNG.uniform(0, 600, (17, 2)).tolist(),
        cov_px2=[[4.0, 0.0, 4.0]] * 17, confidence=[0.9] * 17, occluded=[False] * 16 + [True],
    )


def examples() -> list:
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 2.5]
    return [
        Hello(sensor_id="cam_0", intrinsics=_intrinsics(), extrinsics_guess=Extrinsics.from_matrix(T),
              encoding=Encoding.msgpack),
        HelloAck(sensor_id="cam_0", encoding=Encoding.msgpack, server_time_s=12.5, max_message_bytes=262144,
                 calibration_version=2),
        Percepts(frame_index=42, capture_time_s=1000.25, sent_time_s=1000.26,
                 persons=[_person(), _person(depth=True)], feedback_delay_s=0.05, source_frame=301),
        Percepts(frame_index=0, capture_time_s=1.0, persons=[]),
        Feedback(frameset_id=9, capture_time_s=1000.3, source_capture_time_s=1000.25, server_time_s=1000.27,
                 persons=[_fb_person()]),
        SemanticCloud(frame_index=30, capture_time_s=1000.0,
                      xyz_q=RNG.integers(-3000, 12000, (50, 3)).tolist(),
                      class_ids=np.tile([0, 4, 11], (50, 1)).tolist(),
                      class_prob_q=np.tile([200, 30, 10], (50, 1)).tolist()),
        SemanticCloud(frame_index=31, capture_time_s=1001.0, xyz_q=[], class_ids=[], class_prob_q=[]),
        SensorStatus(fps=29.5, latency_ms=3.2, dropped_frames=1, buffered=0, feedback_delay_s=0.04),
        Error(code=ErrorCode.invalid, detail="bad", field="persons.0.uv_px", message_type="percepts"),
        Notice(text="calibration 3 active", calibration_version=3),
        FeedbackGains(alpha=0.2, beta=0.7, enabled=False),
        Bye(reason="shutdown"),
    ]


def _close(a: object, b: object, rtol: float) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, rtol) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=rtol, abs_tol=1e-3)
    return a == b


def test_every_message_class_has_an_example() -> None:
    assert {type(m) for m in examples()} == set(ALL_MESSAGES)


@pytest.mark.parametrize("encoding", list(Encoding))
@pytest.mark.parametrize("message", examples(), ids=lambda m: m.type)
def test_round_trip(message, encoding: Encoding) -> None:
    payload = encode(message, encoding)
    assert isinstance(payload, str if encoding is Encoding.json else bytes)
    back = decode(payload)
    assert type(back) is type(message)
    # float16 fields (confidence, covariance, depth) keep ~3 significant digits in binary.
    rtol = 0.0 if encoding is Encoding.json else 1e-3
    assert _close(back.model_dump(), message.model_dump(), rtol)


def test_semantic_cloud_is_12_bytes_per_point_and_checked() -> None:
    n = 4096
    msg = SemanticCloud(frame_index=1, capture_time_s=1.0, xyz_q=np.zeros((n, 3), int).tolist(),
                        class_ids=np.zeros((n, 3), int).tolist(), class_prob_q=np.zeros((n, 3), int).tolist())
    assert len(encode(msg, Encoding.msgpack)) <= 12 * n + 64
    with pytest.raises(ValidationError, match="class_ids"):
        SemanticCloud(frame_index=1, capture_time_s=1.0, xyz_q=[[0, 0, 0]], class_ids=[[0, 99, 1]],
                      class_prob_q=[[1, 1, 1]])
    with pytest.raises(ValidationError, match="rows"):
        SemanticCloud(frame_index=1, capture_time_s=1.0, xyz_q=[[0, 0, 0]], class_ids=[], class_prob_q=[])


def test_binary_is_compact() -> None:
    msg = Percepts(frame_index=1, capture_time_s=1.0, persons=[_person() for _ in range(6)])
    per_person = len(encode(msg, Encoding.msgpack)) / 6
    assert per_person <= 400, per_person


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d["persons"][0]["uv_px"].pop(), "uv_px"),
        (lambda d: d["persons"][0]["uv_px"][0].__setitem__(0, float("nan")), "uv_px"),
        (lambda d: d["persons"][0]["confidence"].__setitem__(0, 1.5), "confidence"),
        (lambda d: d["persons"][0]["cov_px2"].__setitem__(0, [1.0, 5.0, 1.0]), "cov_px2"),
        (lambda d: d["persons"][0]["box_px"].__setitem__(2, -1.0), "box_px"),
        (lambda d: d.__setitem__("capture_time_s", -3.0), "capture_time_s"),
        (lambda d: d.__setitem__("persons", [d["persons"][0]] * 65), "persons"),
    ],
)
def test_invalid_percepts_name_the_field(mutate, field: str) -> None:
    d = Percepts(frame_index=1, capture_time_s=1.0, persons=[_person()]).model_dump()
    mutate(d)
    with pytest.raises(ValidationError) as err:
        Percepts.model_validate(d)
    assert any(field in ".".join(map(str, e["loc"])) for e in err.value.errors())


@pytest.mark.parametrize(
    "payload", [b"\xc1\xff garbage", b"\x93\x01\x02\x03", "{not json", '{"type": "nope"}'])
def test_garbage_is_refused(payload) -> None:
    with pytest.raises((DecodeError, ValidationError)):
        decode(payload)


def test_binary_packed_field_with_wrong_length_is_invalid() -> None:
    import msgpack

    good = encode(Percepts(frame_index=1, capture_time_s=1.0, persons=[_person()]), Encoding.msgpack)
    row = msgpack.unpackb(good)
    person = row[5][0]
    person[2] = person[2][:-8]  # uv_px loses its last joint
    with pytest.raises(ValidationError):
        decode(msgpack.packb(row))


def test_camera_projection_matches_opencv() -> None:
    import cv2

    from api.camera import CameraModel

    intr = _intrinsics()
    T = np.eye(4)
    T[:3, 3] = [0.2, -0.1, -1.0]
    cam = CameraModel(intr, T)
    xyz = RNG.uniform([-1, -1, 2], [1, 1, 5], (50, 3))
    uv = cam.project(xyz)
    Tcw = np.linalg.inv(T)
    rvec, _ = cv2.Rodrigues(Tcw[:3, :3])
    ref, _ = cv2.projectPoints(xyz, rvec, Tcw[:3, 3], intr.K_matrix(), intr.dist_coeffs())
    np.testing.assert_allclose(uv, ref[:, 0, :], atol=1e-6)
    # and back: undistorted rays through the camera centre hit the points
    rays = cam.rays_world(uv)
    to_pts = xyz - cam.center_world_m
    to_pts /= np.linalg.norm(to_pts, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, to_pts, atol=1e-6)


def test_extrinsics_must_be_rigid() -> None:
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(ValidationError):
        Extrinsics(T_world_camera=T.tolist())


def test_feedback_gains_are_checked() -> None:
    FeedbackGains(alpha=0.0, beta=0.0)
    for alpha, beta in ((-0.1, 0.5), (0.5, -0.1), (0.5, 0.5), (0.6, 0.5), (math.nan, 0.1)):
        with pytest.raises(ValidationError):
            FeedbackGains(alpha=alpha, beta=beta)


_BINARY_MUTATIONS = [  # (person row index of the field, replacement bytes of one person, field)
    (0, np.array([10.0, 20.0, 5.0, 30.0], "<f4").tobytes(), "box_px"),
    (1, 1.5, "score"),
    (2, np.full((16, 2), 1.0, "<f4").tobytes(), "uv_px"),
    (2, np.r_[np.full(33, 1.0), np.nan].astype("<f4").tobytes(), "uv_px"),
    (3, np.r_[np.full(16, 0.5), 1.5].astype("<f2").tobytes(), "confidence"),
    (4, np.tile([1.0, 5.0, 1.0], (17, 1)).astype("<f2").tobytes(), "cov_px2"),
    (5, np.full(17, -1.0, "<f2").tobytes(), "depth_m"),
]


@pytest.mark.parametrize(("index", "value", "field"), _BINARY_MUTATIONS, ids=[m[2] for m in _BINARY_MUTATIONS])
def test_invalid_binary_persons_name_person_and_field(index: int, value: object, field: str) -> None:
    import msgpack

    good = encode(Percepts(frame_index=1, capture_time_s=1.0, persons=[_person(True), _person(True)]),
                  Encoding.msgpack)
    row = msgpack.unpackb(good)
    row[5][1][index] = value  # the second person's field
    with pytest.raises(ValidationError) as err:
        decode(msgpack.packb(row))
    locs = [".".join(map(str, e["loc"])) for e in err.value.errors()]
    assert f"persons.1.{field}" in locs, locs


def test_binary_persons_with_and_without_depth_keep_none() -> None:
    msg = Percepts(frame_index=1, capture_time_s=1.0, persons=[_person(), _person(True), _person()])
    back = decode(encode(msg, Encoding.msgpack))
    assert [p.depth_m is None for p in back.persons] == [True, False, True]
    np.testing.assert_allclose(back.persons[1].depth_m, msg.persons[1].depth_m, rtol=1e-3)


def test_from_arrays_is_the_constructor_without_lists() -> None:
    p = _person(depth=True)
    q = PersonPercept.from_arrays(p.box_px, p.score, p.uv_px, p.confidence, p.cov_px2, p.depth_m, p.depth_sigma_m,
                                  p.local_track_id)
    assert q == p and isinstance(q.uv_px, np.ndarray) and q.uv_px.dtype == np.float64
    assert q.model_dump_json() == p.model_dump_json()
    many = PersonPercept.list_from_arrays(np.stack([p.box_px] * 3), [p.score] * 3, np.stack([p.uv_px] * 3),
                                          np.stack([p.confidence] * 3), np.stack([p.cov_px2] * 3))
    assert len(many) == 3 and all(m.depth_m is None and m.local_track_id == -1 for m in many)
    np.testing.assert_array_equal(many[2].uv_px, p.uv_px)
    # a changed value makes the models differ, field by field
    assert PersonPercept.from_arrays(p.box_px, p.score, p.uv_px + 1, p.confidence, p.cov_px2) != p


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"uv_px": np.ones((16, 2))}, "uv_px"),
        ({"uv_px": np.full((17, 2), np.inf)}, "uv_px"),
        ({"confidence": np.full(17, 1.5)}, "confidence"),
        ({"cov_px2": np.tile([1.0, 5.0, 1.0], (17, 1))}, "cov_px2"),
        ({"box_px": [5.0, 0.0, 1.0, 1.0]}, "box_px"),
        ({"score": 2.0}, "score"),
        ({"depth_m": np.full(17, 200.0)}, "depth_m"),
    ],
)
def test_from_arrays_refuses_what_the_constructor_refuses(change: dict, field: str) -> None:
    p = _person()
    args = {"box_px": p.box_px, "score": p.score, "uv_px": p.uv_px, "confidence": p.confidence,
            "cov_px2": p.cov_px2} | change
    with pytest.raises(ValidationError) as by_arrays:
        PersonPercept.from_arrays(**args)
    with pytest.raises(ValidationError) as by_model:
        PersonPercept(**{k: np.asarray(v).tolist() for k, v in args.items()})
    assert [e["loc"] for e in by_arrays.value.errors()] == [(field,)]
    assert [e["loc"] for e in by_model.value.errors()] == [(field,)]
    assert by_arrays.value.errors()[0]["msg"] == by_model.value.errors()[0]["msg"]


def test_json_wire_form_is_nested_lists() -> None:
    import json

    p = _person()
    d = json.loads(encode(Percepts(frame_index=1, capture_time_s=1.0, persons=[p]), Encoding.json))["persons"][0]
    assert d["uv_px"] == p.uv_px.tolist() and d["cov_px2"] == p.cov_px2.tolist()
    assert d["box_px"] == [10.0, 20.0, 300.5, 410.25] and "depth_m" not in d
    fb = json.loads(encode(Feedback(frameset_id=1, capture_time_s=1.0, source_capture_time_s=1.0,
                                    server_time_s=1.0, persons=[_fb_person()]), Encoding.json))["persons"][0]
    assert fb["occluded"] == [False] * 16 + [True]


def test_list_from_arrays_names_the_bad_person() -> None:
    p = _person()
    conf = np.stack([p.confidence] * 3)
    conf[2, 4] = -0.1
    with pytest.raises(ValidationError) as err:
        PersonPercept.list_from_arrays(np.stack([p.box_px] * 3), [p.score, 1.2, p.score], np.stack([p.uv_px] * 3),
                                       conf, np.stack([p.cov_px2] * 3))
    assert sorted(e["loc"] for e in err.value.errors()) == [(1, "score"), (2, "confidence")]
