"""The two socket encodings: JSON (text frames, readable) and msgpack (binary frames, compact).

Binary layout: a message is a msgpack array `[type, field_1, field_2, …]` in the model's field
order; nested models are arrays in the same way; fields marked `Packed` are raw little-endian
bytes of their dtype (row-major). Both decoders validate by the same rules (the pydantic models and
their ArrayField markers, api/arrays.py), so a bad value is refused the same way whatever the
encoding; the persons of a binary message are decoded and checked as stacked arrays at once.
"""

from __future__ import annotations

import typing
from functools import cache
from typing import Any, get_args, get_origin

import msgpack
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, TypeAdapter, ValidationError
from pydantic_core import InitErrorDetails

from api.arrays import ArrayField, array_field_of, array_fields, models_from_arrays
from api.messages import MESSAGE_BY_TYPE, Encoding, Message, Packed, _Msg

_MESSAGE_ADAPTER: TypeAdapter[Any] = TypeAdapter(Message)


class DecodeError(ValueError):
    """Bytes that are not a message in the expected encoding (before any field validation)."""


def _packed_of(annotation: Any, metadata: list[Any]) -> Packed | None:
    for m in metadata:
        if isinstance(m, Packed):
            return m
    if get_origin(annotation) is typing.Annotated:
        for m in get_args(annotation)[1:]:
            if isinstance(m, Packed):
                return m
    return None


def _nested_model(annotation: Any) -> tuple[type[BaseModel] | None, bool]:
    """(model class, is_list) when the field holds a model or a list of models."""
    for arg in (annotation, *get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg, False
        if get_origin(arg) is list:
            (inner,) = get_args(arg)
            if isinstance(inner, type) and issubclass(inner, BaseModel):
                return inner, True
    return None, False


@cache
def _spec(cls: type[BaseModel]) -> tuple[tuple[str, Packed | None, type[BaseModel] | None, bool], ...]:
    out = []
    for name, info in cls.model_fields.items():
        if name == "type":
            continue
        packed = _packed_of(info.annotation, list(info.metadata))
        nested, is_list = _nested_model(info.annotation)
        out.append((name, packed, nested, is_list))
    return tuple(out)


def _to_plain(model: BaseModel) -> list[Any]:
    row: list[Any] = []
    for name, packed, nested, is_list in _spec(type(model)):
        value = getattr(model, name)
        if value is None:
            row.append(None)
        elif packed is not None:
            arr = np.asarray(value, dtype=np.float64 if packed.dtype[1] == "f" else packed.dtype)
            if packed.dtype == "<f2":  # saturate instead of overflowing to inf
                arr = np.clip(arr, -65504.0, 65504.0)
            row.append(arr.astype(packed.dtype).tobytes())
        elif nested is not None:
            row.append([_to_plain(v) for v in value] if is_list else _to_plain(value))
        elif isinstance(value, BaseModel):
            row.append(value.model_dump(mode="json"))
        elif isinstance(value, list) and value and isinstance(value[0], BaseModel):
            row.append([v.model_dump(mode="json") for v in value])
        else:
            row.append(value.value if hasattr(value, "value") else value)
    return row


def _packed_array(cls: type[BaseModel], name: str, packed: Packed, value: Any) -> NDArray[Any]:
    """Packed bytes as an array (n,) or (n, cols); DecodeError when they cannot be one."""
    if not isinstance(value, bytes):
        raise DecodeError(f"{cls.__name__}.{name}: expected packed bytes")
    dt = np.dtype(packed.dtype)
    if len(value) % dt.itemsize:
        raise DecodeError(f"{cls.__name__}.{name}: {len(value)} bytes is not a whole number of {dt.str}")
    arr = np.frombuffer(value, dtype=dt)
    if packed.cols:
        if arr.size % packed.cols:
            raise DecodeError(f"{cls.__name__}.{name}: not a multiple of {packed.cols} columns")
        arr = arr.reshape(-1, packed.cols)
    return arr


def _from_plain(cls: type[BaseModel], row: Any) -> dict[str, Any]:
    spec = _spec(cls)
    if not isinstance(row, list) or len(row) != len(spec):
        raise DecodeError(f"{cls.__name__}: expected {len(spec)} fields, got "
                          f"{len(row) if isinstance(row, list) else type(row).__name__}")
    out: dict[str, Any] = {}
    for (name, packed, nested, is_list), value in zip(spec, row, strict=True):
        if value is None:
            out[name] = None
        elif packed is not None:
            arr = _packed_array(cls, name, packed, value)
            # ArrayField fields take the array itself; plain list fields (SemanticCloud) lists.
            out[name] = arr if _is_array_field(cls, name) else arr.tolist()
        elif nested is not None:
            if is_list:
                if not isinstance(value, list):
                    raise DecodeError(f"{cls.__name__}.{name}: expected a list")
                if _has_arrays(nested):
                    out[name] = _models_from_rows(nested, value, name)
                else:
                    out[name] = [_from_plain(nested, v) for v in value]
            else:
                out[name] = _from_plain(nested, value)
        else:
            out[name] = value
    return out


@cache
def _is_array_field(cls: type[BaseModel], name: str) -> bool:
    return array_field_of(cls.model_fields[name]) is not None


@cache
def _has_arrays(cls: type[BaseModel]) -> bool:
    return any(spec is not None for _, spec, _ in array_fields(cls))


@cache
def _row_spec(cls: type[BaseModel]) -> tuple[tuple[str, Packed | None, ArrayField | None, int], ...]:
    """Per field: name, Packed, ArrayField and the byte length of one row's packed array (0: none)."""
    fields = {name: spec for name, spec, _ in array_fields(cls)}
    out = []
    for name, packed, _, _ in _spec(cls):
        array = fields[name] if packed is not None else None
        nbytes = np.dtype(packed.dtype).itemsize * int(np.prod(array.shape)) if packed and array else 0
        out.append((name, packed, array, nbytes))
    return tuple(out)


def _models_from_rows(cls: type[BaseModel], rows: list[Any], name: str) -> list[BaseModel]:
    """The persons of one message at once: each array field's bytes of every row in one array, checked
    by the same rules as one person (api/arrays.py), vectorised over the rows."""
    spec = _row_spec(cls)
    n = len(rows)
    if n == 0:
        return []
    for r in rows:
        if not isinstance(r, list) or len(r) != len(spec):
            raise DecodeError(f"{cls.__name__}: expected {len(spec)} fields, got "
                              f"{len(r) if isinstance(r, list) else type(r).__name__}")
    arrays: dict[str, Any] = {}
    scalars: dict[str, list[Any]] = {}
    problems: list[tuple[int, str, str]] = []
    absent: dict[str, list[bool]] = {}
    for k, (field, packed, array, nbytes) in enumerate(spec):
        column = [r[k] for r in rows]
        if packed is None or array is None:
            scalars[field] = column
            continue
        if None in column:
            if all(v is None for v in column):
                arrays[field] = None
                continue
            if array.optional:  # some rows without: zeros in the batch, None in the model
                absent[field] = [v is None for v in column]
                column = [bytes(nbytes) if v is None else v for v in column]
        for i, v in enumerate(column):
            if not (isinstance(v, bytes) and len(v) == nbytes):
                # Not a whole array of this field: DecodeError for bytes that are no array at all.
                part = _packed_array(cls, field, packed, v) if v is not None else None
                problems.append((i, field, "must be an array" if part is None else array.shape_text()))
        if not problems:
            # One concatenation and one dtype conversion per field for all rows.
            joined = np.frombuffer(b"".join(column), dtype=packed.dtype)
            arrays[field] = joined.reshape(n, *array.shape).astype(array.dtype)
    if problems:
        raise ValidationError.from_exception_data(cls.__name__, [
            InitErrorDetails(type="value_error", loc=(name, i, field), input=None, ctx={"error": ValueError(text)})
            for i, field, text in problems])
    return models_from_arrays(cls, n, arrays, scalars, loc=(name,), absent=absent)


def encode(message: _Msg, encoding: Encoding) -> str | bytes:
    """A message as a WebSocket payload: `str` (text frame) for JSON, `bytes` for msgpack."""
    if encoding is Encoding.json:
        return message.model_dump_json(exclude_none=True)
    row = [type(message).model_fields["type"].default, *_to_plain(message)]
    return msgpack.packb(row, use_bin_type=True)


def decode(payload: str | bytes, encoding: Encoding | None = None) -> Any:
    """Decode and validate one message. Text frames are JSON, binary frames msgpack.

    Raises DecodeError for undecodable bytes and pydantic.ValidationError for invalid fields.
    """
    if isinstance(payload, str) or encoding is Encoding.json:
        try:
            return _MESSAGE_ADAPTER.validate_json(payload)
        except ValueError as e:
            if "Invalid JSON" in str(e) or "json_invalid" in str(e):
                raise DecodeError(f"not valid JSON: {str(e).splitlines()[-1].strip()}") from None
            raise
    try:
        row = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"not valid msgpack: {e}") from None
    if not isinstance(row, list) or not row or not isinstance(row[0], str):
        raise DecodeError("binary message must be an array starting with its type")
    cls = MESSAGE_BY_TYPE.get(row[0])
    if cls is None:
        raise DecodeError(f"unknown message type {row[0]!r}")
    return cls.model_validate(_from_plain(cls, row[1:]))


def message_type_of(payload: str | bytes) -> str | None:
    """Best-effort type tag of a payload that failed to decode (for error replies)."""
    try:
        if isinstance(payload, str):
            import json

            obj = json.loads(payload)
            return obj.get("type") if isinstance(obj, dict) else None
        row = msgpack.unpackb(payload, raw=False)
        return row[0] if isinstance(row, list) and row and isinstance(row[0], str) else None
    except Exception:
        return None
