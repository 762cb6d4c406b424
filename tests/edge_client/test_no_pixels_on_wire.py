"""No outgoing message can carry pixel data.

1. The contract: every field of every sensor→server message (walked recursively from
   api.messages.SensorToServer) is a number, an enum/literal, a short bounded string, a nested
   model, or a list whose length the model bounds — arrays are keypoint-shaped (≤ 17 rows of
   ≤ 4 columns, or ≤ 8 lens coefficients), model lists hold ≤ 64 persons; a numpy array field
   has the fixed, keypoint-shaped shape of its `api.arrays.ArrayField`. No bytes, dicts, Any or
   unbounded strings/lists/arrays. Bounds are *probed*: a list one element longer than the largest
   accepted length, or an array one row (or column) larger than its shape, must be refused.
   One reviewed exception: a semantic point cloud (`SemanticCloud`, when the contract has it) is
   3D geometry in metres plus class labels per point — no intensity or colour channel — so its
   per-point arrays may hold up to MAX_CLOUD_POINTS rows of ≤ 3 columns (`BULK_GEOMETRY`). A new
   outgoing message fails here until it has a sample and is reviewed the same way.
2. The daemon: everything it puts on the socket decodes as one of those message classes (pydantic
   with extra="forbid" refuses unknown keys), so nothing else reaches the wire.
"""

from __future__ import annotations

import asyncio
import importlib
import types
import typing
from enum import Enum
from typing import Any, get_args, get_origin

import numpy as np
import pytest
from edge_fake_backend import FakeBackend
from edge_samples import EXTRINSICS, INTRINSICS, person
from pydantic import BaseModel, ValidationError

import api.messages as contract
from api.arrays import ArrayField
from api.messages import Bye, Hello, Percepts, SensorStatus, SensorToServer
from edge_client.daemon import Sensor
from edge_client.settings import Settings

MAX_ARRAY_ROWS = 17  # COCO-17 keypoints
MAX_ARRAY_COLS = 4  # a box (x0, y0, x1, y1); keypoint rows have 2 (uv) or 3 (covariance) columns
MAX_LENS_COEFFS = 8
MAX_MODEL_LIST = 64
MAX_STRING_CHARS = 256

SAMPLES: dict[type[BaseModel], BaseModel] = {
    Hello: Hello(sensor_id="cam_0", intrinsics=INTRINSICS, extrinsics_guess=EXTRINSICS),
    Percepts: Percepts(frame_index=1, capture_time_s=1.0, persons=[person()]),
    SensorStatus: SensorStatus(fps=30.0),
    Bye: Bye(reason="done"),
}
# Point geometry + class labels, reviewed as not-an-image (see the module docstring).
BULK_GEOMETRY = {"SemanticCloud.xyz_q", "SemanticCloud.class_ids", "SemanticCloud.class_prob_q"}
_CLOUD = getattr(contract, "SemanticCloud", None)
if _CLOUD is not None:
    _K = int(importlib.import_module("api.semantics").TOP_K_CLASSES)
    SAMPLES[_CLOUD] = _CLOUD(frame_index=1, capture_time_s=1.0, xyz_q=[[1, 2, 3], [4, 5, 6]],
                             class_ids=[list(range(_K))] * 2, class_prob_q=[[200] + [0] * (_K - 1)] * 2)


def sensor_to_server_classes() -> list[type[BaseModel]]:
    union = get_args(SensorToServer)[0]
    return list(get_args(union))


def strip(tp: Any) -> tuple[Any, list[Any]]:
    """(base type, metadata) with Annotated and `X | None` unwrapped."""
    meta: list[Any] = []
    while True:
        if get_origin(tp) is typing.Annotated:
            tp, *m = get_args(tp)
            meta += m
            continue
        if get_origin(tp) in (typing.Union, types.UnionType):
            args = [a for a in get_args(tp) if a is not type(None)]
            if len(args) == 1:
                tp = args[0]
                continue
        return tp, meta


def max_length(meta: list[Any]) -> int | None:
    for m in meta:
        for attr in ("max_length",):
            v = getattr(m, attr, None)
            if v is not None:
                return int(v)
        for inner in getattr(m, "metadata", []) or []:
            v = getattr(inner, "max_length", None)
            if v is not None:
                return int(v)
    return None


def pattern_bound(meta: list[Any]) -> int | None:
    """Upper length bound of a `^...{a,b}$` pattern, if any."""
    import re

    for m in meta:
        for inner in [m, *(getattr(m, "metadata", []) or [])]:
            pat = getattr(inner, "pattern", None)
            if pat:
                found = re.search(r"\{\d+,(\d+)\}\$$", pat)
                if found:
                    return int(found.group(1))
    return None


def refuses(cls: type[BaseModel], data: dict[str, Any]) -> bool:
    try:
        cls.model_validate(data)
    except ValidationError:
        return True
    return False


def set_path(data: Any, path: list[Any], value: Any) -> None:
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def get_path(data: Any, path: list[Any]) -> Any:
    for key in path:
        data = data[key]
    return data


def check(top: type[BaseModel], data: dict[str, Any], tp: Any, path: list[Any], problems: list[str]) -> int:
    """Checks one field; returns an upper bound of the scalars it can hold."""
    base, meta = strip(tp)
    name = ".".join(map(str, [top.__name__, *path]))
    if isinstance(base, type) and issubclass(base, BaseModel):
        total = 0
        for field_name, info in base.model_fields.items():
            if field_name in ("type", "protocol_version"):
                continue
            annotated = info.annotation
            if info.metadata:
                annotated = typing.Annotated[info.annotation, *info.metadata]
            total += check(top, data, annotated, [*path, field_name], problems)
        return total
    if base in (int, float, bool) or (isinstance(base, type) and issubclass(base, Enum)) \
            or get_origin(base) is typing.Literal:
        return 1
    if base is str:
        bound = max_length(meta) or pattern_bound(meta)
        if bound is None or bound > MAX_STRING_CHARS:
            problems.append(f"{name}: free string without a bound ≤ {MAX_STRING_CHARS} chars")
        return 1
    if get_origin(base) is list:
        (item,) = get_args(base)
        value = get_path(data, path)
        if value is None or len(value) == 0:
            problems.append(f"{name}: the sample must hold a non-empty list to probe its bound")
            return 0
        bound = max_length(meta)
        if bound is None:
            longer = [*value, value[-1]]
            mutated = _copy(data)
            set_path(mutated, path, longer)
            if not refuses(top, mutated):
                problems.append(f"{name}: accepts {len(longer)} entries and has no max_length")
                return 0
            bound = len(value)
        item_base, _ = strip(item)
        is_model = isinstance(item_base, type) and issubclass(item_base, BaseModel)
        limit = MAX_MODEL_LIST if is_model else max(MAX_ARRAY_ROWS, MAX_LENS_COEFFS)
        if name in BULK_GEOMETRY:
            max_points = getattr(contract, "MAX_CLOUD_POINTS", 0)
            if bound > max_points:
                problems.append(f"{name}: {bound} points > MAX_CLOUD_POINTS {max_points}")
            row = get_path(data, [*path, 0])
            if len(row) > 3:
                problems.append(f"{name}: {len(row)} values per point > 3")
            return 0
        if get_origin(item_base) is list and bound > MAX_ARRAY_ROWS:
            problems.append(f"{name}: {bound} rows > {MAX_ARRAY_ROWS}")
        if bound > limit:
            problems.append(f"{name}: up to {bound} entries > {limit}")
        per_item = check(top, data, item, [*path, 0], problems)
        if get_origin(item_base) is list:  # a 2-D array: its rows must be short too
            row = get_path(data, [*path, 0])
            cols = len(row)
            if cols > MAX_ARRAY_COLS:
                problems.append(f"{name}: rows of {cols} > {MAX_ARRAY_COLS}")
        return bound * per_item
    if get_origin(base) is np.ndarray or base is np.ndarray:
        return check_array(top, data, meta, path, name, problems)
    problems.append(f"{name}: type {base!r} could carry arbitrary data")
    return 0


def check_array(top: type[BaseModel], data: dict[str, Any], meta: list[Any], path: list[Any], name: str,
                problems: list[str]) -> int:
    """A numpy array field: bounded only by its ArrayField's fixed shape, which is probed (one more
    row, and for 2-D arrays one more column, must be refused)."""
    fields = [m for m in meta if isinstance(m, ArrayField)]
    if not fields:
        problems.append(f"{name}: numpy array without an ArrayField shape could carry arbitrary data")
        return 0
    shape = fields[0].shape
    value = get_path(data, path)
    if value is None or len(value) == 0:
        problems.append(f"{name}: the sample must hold the array to probe its bound")
        return 0
    probes = [[*value, value[-1]]]
    if len(shape) == 2:
        probes.append([[*row, row[-1]] for row in value])
    for probe in probes:
        mutated = _copy(data)
        set_path(mutated, path, probe)
        if not refuses(top, mutated):
            problems.append(f"{name}: accepts shape {np.shape(probe)} beyond its ArrayField shape {shape}")
    if len(shape) > 2 or shape[0] > max(MAX_ARRAY_ROWS, MAX_LENS_COEFFS):
        problems.append(f"{name}: shape {shape} is not keypoint-shaped")
    if len(shape) == 2 and (shape[0] > MAX_ARRAY_ROWS or shape[1] > MAX_ARRAY_COLS):
        problems.append(f"{name}: shape {shape} > {MAX_ARRAY_ROWS}×{MAX_ARRAY_COLS}")
    return int(np.prod(shape))


def _copy(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _copy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_copy(v) for v in data]
    return data


def test_every_sensor_to_server_message_has_a_sample() -> None:
    assert set(sensor_to_server_classes()) == set(SAMPLES)


@pytest.mark.parametrize("cls", sensor_to_server_classes(), ids=lambda c: c.__name__)
def test_no_field_can_hold_an_image(cls: type[BaseModel]) -> None:
    data = SAMPLES[cls].model_dump(mode="json")
    problems: list[str] = []
    capacity = check(cls, data, cls, [], problems)
    assert not problems, "\n".join(problems)
    if cls.__name__ == "SemanticCloud":
        return
    # Percepts is the largest: 64 persons × (4 box + 1 score + 17 × (2 uv + 1 conf + 3 cov + 2 depth)
    # + 1 track id) + 5 header numbers ≈ 9 k bounded numbers, keypoint-shaped — not a pixel buffer.
    assert capacity <= MAX_MODEL_LIST * (6 + MAX_ARRAY_ROWS * 8) + 5


def test_an_image_shaped_payload_is_refused() -> None:
    image_rows = [[0.0, 0.0]] * 480
    bad = SAMPLES[Percepts].model_dump(mode="json")
    bad["persons"][0]["uv_px"] = image_rows
    with pytest.raises(ValidationError):
        Percepts.model_validate(bad)
    with pytest.raises(ValidationError):
        Percepts.model_validate({**SAMPLES[Percepts].model_dump(mode="json"), "image": "iVBORw0KGgo="})


def test_the_daemon_puts_only_contract_messages_on_the_wire() -> None:
    from test_sensor_daemon import FakePerception, FakeSource

    async def scenario() -> FakeBackend:
        backend = FakeBackend(token="secret-token")
        await backend.start()
        s = Settings(server_url=backend.url, sensor_id="cam_0", token="secret-token", status_period_s=0.05)
        await asyncio.wait_for(Sensor(s, FakeSource(10, 100.0), FakePerception()).run(), 10.0)
        await backend.stop()
        return backend

    backend = asyncio.run(scenario())
    kinds = {type(r.message) for r in backend.received}
    assert kinds <= set(sensor_to_server_classes())
    assert {Hello, Percepts, SensorStatus, Bye} <= kinds
    biggest = max(r.size_bytes for r in backend.received)
    assert biggest < 4096, f"a {biggest} B message from one-person frames"
