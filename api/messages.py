"""Every message that crosses a sensor socket, discriminated by its `type` literal.

Person arrays are numpy arrays whose rules live in an `ArrayField` marker (api/arrays.py), and
nested lists in JSON, so the JSON encoding is readable; each array field carries a `Packed` marker
that tells the binary codec (api/codec.py) its dtype, so the binary encoding stays small (≈300 B
per person). Other arrays (SemanticCloud) are plain lists. 2×2 covariances travel as their three
unique entries (xx, xy, yy), px².
Times are seconds on the sensor's clock (`capture_time_s`) or the server's (`server_time_s`); the
deployment keeps clocks in sync (NTP/PTP), as the published system did.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from api.arrays import ArrayField, models_from_arrays, psd_rows, same_fields, unordered_box
from api.camera import Extrinsics, Intrinsics
from api.joints import N_COCO
from api.semantics import N_CLASSES, TOP_K_CLASSES
from api.version import PROTOCOL_VERSION, SOFTWARE_VERSION

MAX_PERSONS_PER_MESSAGE = 64
# Points per SemanticCloud message: 12 B each in binary (3 × int16 + 3 class ids + 3 probabilities),
# so a full message is ≈ 49 kB binary and ≈ 150 kB JSON, both under the default 256 kB frame bound.
# A sensor splits a larger cloud into several messages.
MAX_CLOUD_POINTS = 4096
SENSOR_ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"


@dataclass(frozen=True)
class Packed:
    """Binary-codec marker: the field is a numeric array stored as raw little-endian `dtype`."""

    dtype: str  # numpy dtype string, e.g. "<f4"
    cols: int = 0  # row length for 2-D arrays (0 = 1-D)


Finite = Annotated[float, Field(allow_inf_nan=False)]
SensorId = Annotated[str, Field(pattern=SENSOR_ID_PATTERN)]


class SensorKind(StrEnum):
    static = "static"
    mobile = "mobile"
    robot = "robot"


class Capability(StrEnum):
    keypoints = "keypoints"
    depth = "depth"
    semantic_cloud = "semantic_cloud"
    objects = "objects"


class Encoding(StrEnum):
    json = "json"
    msgpack = "msgpack"


class ErrorCode(StrEnum):
    malformed = "malformed"  # not decodable in the negotiated encoding
    invalid = "invalid"  # decodable but a field is out of range / wrong shape
    too_large = "too_large"  # frame exceeds the server's message size bound
    unsupported_version = "unsupported_version"
    unexpected = "unexpected"  # message type not allowed in this state of the socket
    forbidden = "forbidden"  # publishing as another sensor, bad token
    unknown_sensor = "unknown_sensor"
    overloaded = "overloaded"  # queue full: oldest percepts dropped


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")
    protocol_version: int = PROTOCOL_VERSION


# The person fields' array rules, shared by every encoding (api/arrays.py).
BOX = ArrayField((4,), rule=unordered_box, rule_text="box_px must be x0 ≤ x1 and y0 ≤ y1")
UV = ArrayField((N_COCO, 2))
COV = ArrayField((N_COCO, 3), rule=psd_rows, rule_text="cov_px2[{i}] is not positive semi-definite")
UNIT = ArrayField((N_COCO,), lo=0.0, hi=1.0)
DEPTH = ArrayField((N_COCO,), lo=0.0, hi=100.0, optional=True)
FLAGS = ArrayField((N_COCO,), kind="bool")
FloatArray = NDArray[np.float64]


def _f64(a: ArrayLike) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


class _ArrayModel(BaseModel):
    """A message part with numpy array fields (ArrayField): equal when every field is."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return same_fields(self, other, tuple(type(self).model_fields))

    __hash__ = None  # type: ignore[assignment]


class PersonPercept(_ArrayModel):
    """One person detected by a sensor: box, score and the 17 COCO keypoints with uncertainty.

    Array fields are float64 numpy arrays (nested lists in JSON); build one from arrays with
    `from_arrays`, or all persons of a frame at once with `list_from_arrays` (same checks, vectorised).
    """

    box_px: Annotated[FloatArray, Packed("<f4"), BOX, Field(description="x0, y0, x1, y1 in distorted image pixels")]
    score: Annotated[float, Field(ge=0.0, le=1.0)]
    uv_px: Annotated[FloatArray, Packed("<f4", 2), UV,
                     Field(description="shape (17, 2): keypoint pixels (distorted image), COCO-17")]
    confidence: Annotated[FloatArray, Packed("<f2"), UNIT,
                          Field(description="shape (17,): peak confidence; 0 = not detected")]
    cov_px2: Annotated[FloatArray, Packed("<f2", 3), COV,
                       Field(description="shape (17, 3): 2×2 covariance as (xx, xy, yy), px²")]
    depth_m: Annotated[FloatArray | None, Packed("<f2"), DEPTH,
                       Field(description="shape (17,): per-joint depth along +Z, m; 0 = none")] = None
    depth_sigma_m: Annotated[FloatArray | None, Packed("<f2"), DEPTH,
                             Field(description="shape (17,): depth standard deviation, m")] = None
    local_track_id: Annotated[int, Field(ge=-1, lt=2**31)] = -1

    @classmethod
    def from_arrays(
        cls, box_px: ArrayLike, score: float, uv_px: ArrayLike, confidence: ArrayLike, cov_px2: ArrayLike,
        depth_m: ArrayLike | None = None, depth_sigma_m: ArrayLike | None = None, local_track_id: int = -1,
    ) -> PersonPercept:
        """One person from arrays box (4,), uv (17, 2), confidence (17,), cov (17, 3), depth (17,):
        the constructor's checks on the arrays themselves, no nested lists. Raises ValidationError.

        (Measured per person, CPU: 23 µs from float64 arrays, 34 µs from `.tolist()` lists; for
        the persons of a frame `list_from_arrays` checks them together, 13.5 µs each at 4.)"""
        return cls(box_px=_f64(box_px), score=score, uv_px=_f64(uv_px), confidence=_f64(confidence),
                   cov_px2=_f64(cov_px2), depth_m=None if depth_m is None else _f64(depth_m),
                   depth_sigma_m=None if depth_sigma_m is None else _f64(depth_sigma_m),
                   local_track_id=local_track_id)

    @classmethod
    def list_from_arrays(
        cls, box_px: ArrayLike, score: ArrayLike, uv_px: ArrayLike, confidence: ArrayLike, cov_px2: ArrayLike,
        depth_m: ArrayLike | None = None, depth_sigma_m: ArrayLike | None = None,
        local_track_id: ArrayLike | None = None,
    ) -> list[PersonPercept]:
        """P persons from stacked arrays: box (P, 4), score (P,), uv (P, 17, 2), confidence (P, 17),
        cov (P, 17, 3), depth and its σ (P, 17) or None, local_track_id (P,) or None (all -1).

        Checked at once over all persons; raises ValidationError naming person and field
        (loc (i, field)). Each person holds row views of the stacked float64 arrays."""
        arrays = {"box_px": box_px, "uv_px": uv_px, "confidence": confidence, "cov_px2": cov_px2,
                  "depth_m": depth_m, "depth_sigma_m": depth_sigma_m}
        n = len(np.asarray(score).reshape(-1))
        scalars = {"score": score, "local_track_id": [-1] * n if local_track_id is None else local_track_id}
        return models_from_arrays(cls, n, arrays, scalars)


class Hello(_Msg):
    """First message of a sensor socket: who it is, its lens, what it can send, its encoding."""

    type: Literal["hello"] = "hello"
    sensor_id: SensorId
    kind: SensorKind = SensorKind.static
    intrinsics: Intrinsics
    extrinsics_guess: Extrinsics | None = Field(
        default=None, description="rough T_world_camera (tape measure); used until a calibration exists")
    # Bounded like every sensor→server field, so no message can smuggle pixel data.
    capabilities: list[Capability] = Field(default_factory=lambda: [Capability.keypoints],
                                           max_length=len(Capability))
    software_version: str = Field(default=SOFTWARE_VERSION, max_length=64)
    encoding: Encoding = Encoding.json
    nominal_rate_hz: Annotated[float, Field(gt=0, le=1000)] = 30.0


class HelloAck(_Msg):
    """The server's answer to a hello: the accepted encoding (used from the next message on)."""

    type: Literal["hello_ack"] = "hello_ack"
    sensor_id: SensorId
    encoding: Encoding
    server_time_s: Finite
    max_message_bytes: int
    calibration_version: int | None = None


class Percepts(_Msg):
    """The persons one sensor saw in one frame."""

    type: Literal["percepts"] = "percepts"
    frame_index: Annotated[int, Field(ge=0, lt=2**53)]
    capture_time_s: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    sent_time_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    persons: Annotated[list[PersonPercept], Field(max_length=MAX_PERSONS_PER_MESSAGE)]
    feedback_delay_s: Annotated[float, Field(ge=0, le=60, allow_inf_nan=False)] = 0.0
    source_frame: Annotated[int, Field(ge=-1)] = Field(
        default=-1, description="frame number of the recording being replayed (Shelf frame), -1 live")


class FeedbackPerson(_ArrayModel):
    """One fused person as the receiving sensor should see it at `Feedback.capture_time_s`.

    Array fields are numpy arrays (nested lists in JSON)."""

    track_id: Annotated[int, Field(ge=0, lt=2**31)]
    box_px: Annotated[FloatArray, Packed("<f4"), ArrayField((4,))]
    uv_px: Annotated[FloatArray, Packed("<f4", 2), UV, Field(description="shape (17, 2), distorted px")]
    cov_px2: Annotated[FloatArray, Packed("<f2", 3), ArrayField((N_COCO, 3)),
                       Field(description="shape (17, 3): xx, xy, yy")]
    confidence: Annotated[FloatArray, Packed("<f2"), UNIT,
                          Field(description="shape (17,): fused confidence; 0 = no estimate")]
    occluded: Annotated[NDArray[np.bool_], Packed("|b1"), FLAGS,
                        Field(description="shape (17,): ray blocked by the map")]


class Feedback(_Msg):
    """Semantic feedback for one sensor, predicted for `capture_time_s` (its next capture)."""

    type: Literal["feedback"] = "feedback"
    frameset_id: Annotated[int, Field(ge=0)]
    capture_time_s: Finite
    source_capture_time_s: Finite = Field(
        description="capture time of this sensor's percepts that produced it (for round-trip latency)")
    server_time_s: Finite
    persons: Annotated[list[FeedbackPerson], Field(max_length=MAX_PERSONS_PER_MESSAGE)]


class SemanticCloud(_Msg):
    """Part of one RGB-D frame's semantic point cloud, in the sensor's camera frame (OpenCV: +Z
    forward, +Y down), voxel-filtered on the sensor. 12 bytes per point in binary.

    Per point the `TOP_K_CLASSES` most likely classes of api.semantics.INDOOR_CLASSES with their
    probabilities quantised to 1/255; the remaining mass belongs evenly to the other classes.
    """

    type: Literal["semantic_cloud"] = "semantic_cloud"
    frame_index: Annotated[int, Field(ge=0, lt=2**53)]
    capture_time_s: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    quantum_m: Annotated[float, Field(gt=0, le=0.05, description="coordinate step of xyz_q, m")] = 0.001
    xyz_q: Annotated[list[list[int]], Packed("<i2", 3), Field(
        max_length=MAX_CLOUD_POINTS,
        description="shape (N, 3): camera-frame point = xyz_q · quantum_m, metres")]
    class_ids: Annotated[list[list[int]], Packed("|u1", TOP_K_CLASSES), Field(
        max_length=MAX_CLOUD_POINTS, description="shape (N, K): most likely class ids, best first")]
    class_prob_q: Annotated[list[list[int]], Packed("|u1", TOP_K_CLASSES), Field(
        max_length=MAX_CLOUD_POINTS, description="shape (N, K): their probabilities × 255")]

    @model_validator(mode="after")
    def _shapes(self) -> SemanticCloud:
        n = len(self.xyz_q)
        for name, cols, hi in (("xyz_q", 3, 32767), ("class_ids", TOP_K_CLASSES, N_CLASSES - 1),
                               ("class_prob_q", TOP_K_CLASSES, 255)):
            rows = getattr(self, name)
            if len(rows) != n:
                raise ValueError(f"{name} has {len(rows)} rows, xyz_q has {n}")
            arr = np.asarray(rows, dtype=np.int64) if n else np.zeros((0, cols), np.int64)
            if arr.ndim != 2 or arr.shape[1] != cols:
                raise ValueError(f"{name} must be N×{cols}")
            lo = -32768 if name == "xyz_q" else 0
            if arr.size and (arr.min() < lo or arr.max() > hi):
                raise ValueError(f"{name} values must lie in [{lo}, {hi}]")
            if name == "class_prob_q" and n and arr.sum(axis=1).max() > 255 + TOP_K_CLASSES:
                raise ValueError("class_prob_q of a point must sum to at most 255")
        return self


class SensorStatus(_Msg):
    """Periodic health of a sensor (about 1 Hz)."""

    type: Literal["status"] = "status"
    fps: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    latency_ms: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    dropped_frames: Annotated[int, Field(ge=0)] = 0
    buffered: Annotated[int, Field(ge=0)] = 0
    feedback_delay_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0


class Error(_Msg):
    """The server refused a message; the socket stays open (except for hello/auth errors)."""

    type: Literal["error"] = "error"
    code: ErrorCode
    detail: str
    field: str | None = None
    message_type: str | None = None


class Notice(_Msg):
    """Server notices: calibration changed, shutting down, feedback switched off …"""

    type: Literal["notice"] = "notice"
    level: Literal["info", "warning"] = "info"
    text: str
    calibration_version: int | None = None


class FeedbackGains(_Msg):
    """The feedback fusion gains every sensor should use from now on (3D view control); sent to each
    sensor on connect too, once an operator has set them. Sensors apply them to their perception's
    FeedbackSettings (edge_client.perception.feedback_fusion: α, β ≥ 0, α+β < 1)."""

    type: Literal["feedback_gains"] = "feedback_gains"
    alpha: Annotated[float, Field(ge=0.0, lt=1.0, allow_inf_nan=False)]
    beta: Annotated[float, Field(ge=0.0, lt=1.0, allow_inf_nan=False)]
    enabled: bool = True

    @model_validator(mode="after")
    def _sum(self) -> FeedbackGains:
        if self.alpha + self.beta >= 1.0:
            raise ValueError("alpha + beta must be below 1")
        return self


class Bye(_Msg):
    """Either side closes the session cleanly."""

    type: Literal["bye"] = "bye"
    reason: str = Field(default="", max_length=256)


SensorToServer = Annotated[Hello | Percepts | SemanticCloud | SensorStatus | Bye, Field(discriminator="type")]
ServerToSensor = Annotated[HelloAck | Feedback | FeedbackGains | Error | Notice | Bye,
                           Field(discriminator="type")]
Message = Annotated[
    Hello | HelloAck | Percepts | SemanticCloud | Feedback | FeedbackGains | SensorStatus | Error | Notice
    | Bye,
    Field(discriminator="type"),
]

ALL_MESSAGES: tuple[type[_Msg], ...] = (
    Hello, HelloAck, Percepts, SemanticCloud, Feedback, FeedbackGains, SensorStatus, Error, Notice, Bye)
MESSAGE_BY_TYPE: dict[str, type[_Msg]] = {m.model_fields["type"].default: m for m in ALL_MESSAGES}
