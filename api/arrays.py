"""Array fields of the person messages: numpy arrays in Python, nested lists in JSON, raw
little-endian bytes in binary (api/codec.py).

Each field's rules (shape, finite, inclusive range, a per-row rule) live in one `ArrayField` and are
vectorised over a leading person axis: one person built from arrays or lists (JSON), and all the
persons of a binary message at once, are checked by the same code and refused with the same words.
A message holds the array it was given (no copy when the dtype already matches): do not modify it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, GetCoreSchemaHandler, GetJsonSchemaHandler, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import InitErrorDetails, core_schema

# A row rule: the (P, *shape) arrays of P persons -> (P, shape[0]) True where a row is bad.
RowRule = Callable[[NDArray[Any]], NDArray[np.bool_]]


def psd_rows(cov3: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(P, J, 3) covariances as (xx, xy, yy) -> (P, J) not positive semi-definite.

    A PSD 2×2 has xx, yy ≥ 0 and xy² ≤ xx·yy; the tolerance absorbs float16 rounding."""
    xx, xy, yy = cov3[..., 0], cov3[..., 1], cov3[..., 2]
    return (xx < 0) | (yy < 0) | (xy * xy > xx * yy * (1 + 5e-3) + 1e-6)


def unordered_box(box: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(P, 4) boxes x0, y0, x1, y1 -> (P, 1) True where x1 < x0 or y1 < y0."""
    return ((box[:, 2] < box[:, 0]) | (box[:, 3] < box[:, 1]))[:, None]


@dataclass(frozen=True)
class ArrayField:
    """Pydantic marker of a numeric array field with a fixed shape per person.

    shape: per person, e.g. (17, 2); kind: float (stored float64, must be finite) or bool;
    lo/hi: inclusive range of every entry; rule/rule_text: a per-row check and what it says, where
    `{i}` is the first bad row (e.g. "cov_px2[{i}] is not positive semi-definite").
    """

    shape: tuple[int, ...]
    kind: Literal["float", "bool"] = "float"
    lo: float | None = None
    hi: float | None = None
    rule: RowRule | None = None
    rule_text: str = ""
    optional: bool = False

    @property
    def dtype(self) -> type[np.generic]:
        return np.float64 if self.kind == "float" else np.bool_

    def shape_text(self) -> str:
        if len(self.shape) == 1:
            return f"must have {self.shape[0]} entries"
        return "must be " + "×".join(map(str, self.shape))

    def coerce(self, value: Any) -> NDArray[Any]:
        """One person's value (array or nested lists) as an array of this field's dtype and shape.

        Raises ValueError naming what is wrong (shape, non-numbers)."""
        if isinstance(value, np.ndarray) and value.dtype == self.dtype:
            arr = value
        elif self.kind == "bool":
            arr = np.asarray(value)
            if arr.dtype != np.bool_ and arr.size:
                raise ValueError("entries must be booleans")
            arr = arr.astype(np.bool_, copy=False)
        else:
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{self.shape_text()} numbers") from None
        if arr.shape != self.shape:
            raise ValueError(self.shape_text())
        return arr

    def errors(self, batch: NDArray[Any]) -> list[tuple[int, str]]:
        """(person index, what is wrong) for every bad person of a (P, *shape) batch; [] when all
        are good (the common case costs a few vectorised reductions)."""
        if self._all_good(batch):
            return []
        axes = tuple(range(1, batch.ndim))
        if self.kind == "bool":
            bad_value = np.zeros(batch.shape[0], bool)
        else:
            with np.errstate(invalid="ignore"):
                out = ~np.isfinite(batch)
                if self.lo is not None:
                    out |= batch < self.lo
                if self.hi is not None:
                    out |= batch > self.hi
            bad_value = out.any(axis=axes) if axes else out
        bad_row = self.rule(batch) if self.rule is not None else np.zeros((batch.shape[0], 1), bool)
        if not (bad_value.any() or bad_row.any()):
            return []
        found = []
        for p in np.flatnonzero(bad_value | bad_row.any(axis=1)).tolist():
            if bad_value[p]:
                found.append((p, self._value_text()))
            else:
                found.append((p, self.rule_text.format(i=int(np.argmax(bad_row[p])))))
        return found

    def _all_good(self, batch: NDArray[Any]) -> bool:
        """One or two reductions over the whole batch (min/max are NaN when any entry is)."""
        if self.rule is not None and self.rule(batch).any():
            return False
        if self.kind == "bool" or batch.size == 0:
            return True
        if self.lo is None and self.hi is None:
            return bool(np.isfinite(batch).all())
        lo, hi = batch.min(), batch.max()
        return bool((self.lo is None or lo >= self.lo) and (self.hi is None or hi <= self.hi)
                    and np.isfinite(lo) and np.isfinite(hi))

    def _value_text(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"entries must be finite and lie in [{self.lo:g}, {self.hi:g}]"
        return "entries must be finite"

    def validate_one(self, value: Any) -> NDArray[Any] | None:
        if value is None and self.optional:
            return None
        arr = self.coerce(value)
        found = self.errors(arr[None])
        if found:
            raise ValueError(found[0][1])
        return arr

    # pydantic hooks -----------------------------------------------------------------------------
    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate_one,
            serialization=core_schema.plain_serializer_function_ser_schema(_to_lists))

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        item: JsonSchemaValue = {"type": "number" if self.kind == "float" else "boolean"}
        if self.lo is not None:
            item["minimum"] = self.lo
        if self.hi is not None:
            item["maximum"] = self.hi
        for n in reversed(self.shape):
            item = {"type": "array", "items": item, "minItems": n, "maxItems": n}
        return {"anyOf": [item, {"type": "null"}]} if self.optional else item


def _to_lists(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else value


def same_fields(a: Any, b: Any, names: tuple[str, ...]) -> bool:
    """Field-by-field equality where array fields compare element-wise (np.array_equal)."""
    for n in names:
        x, y = getattr(a, n), getattr(b, n)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


M = TypeVar("M", bound=BaseModel)


def array_field_of(info: FieldInfo) -> ArrayField | None:
    return next((m for m in info.metadata if isinstance(m, ArrayField)), None)


@cache
def array_fields(cls: type[BaseModel]) -> tuple[tuple[str, ArrayField | None, bool], ...]:
    """(name, ArrayField or None, required) of every field of `cls`, in order."""
    return tuple((name, array_field_of(info), info.is_required()) for name, info in cls.model_fields.items())


@cache
def _scalar_adapter(cls: type[BaseModel], name: str) -> TypeAdapter[Any]:
    """Validates a list of one scalar field's values by the field's own type and constraints."""
    info = cls.model_fields[name]
    return TypeAdapter(list[Annotated[info.annotation, *info.metadata]])  # type: ignore[name-defined]


def models_from_arrays(
    cls: type[M], n: int, arrays: Mapping[str, Any], scalars: Mapping[str, Sequence[Any]],
    loc: tuple[str | int, ...] = (), absent: Mapping[str, Sequence[bool]] | None = None,
) -> list[M]:
    """n models of `cls` from stacked array fields (n, *shape) and lists of n scalar values, every
    field checked at once over the n rows by its own rules (ArrayField, or the scalar's pydantic
    type). Raises ValidationError naming the row and field (loc + (i, field)). `absent`: per
    optional field, the rows that have None (their batch rows are ignored)."""
    fields: dict[str, Any] = {}
    problems: list[InitErrorDetails] = []
    for name, spec, required in array_fields(cls):
        if spec is not None:
            value = arrays.get(name)
            if value is None:
                if not spec.optional:
                    problems.append(_problem(loc, None, name, "field required", None))
                fields[name] = None
                continue
            batch = np.asarray(value, dtype=spec.dtype)
            if batch.shape != (n, *spec.shape):
                problems.append(_problem(loc, None, name, spec.shape_text(), None))
                continue
            skip = absent.get(name) if absent else None
            problems += [_problem(loc, i, name, text, None) for i, text in spec.errors(batch)
                         if skip is None or not skip[i]]
            fields[name] = batch if skip is None else [None if skip[i] else batch[i] for i in range(n)]
        elif name in scalars:
            try:
                fields[name] = _scalar_adapter(cls, name).validate_python(list(scalars[name]))
            except ValidationError as e:
                problems += [InitErrorDetails(type=err["type"], loc=(*loc, *err["loc"], name),  # type: ignore[typeddict-item]
                                              input=err["input"], ctx=err.get("ctx", {})) for err in e.errors()]
            if name in fields and len(fields[name]) != n:
                problems.append(_problem(loc, None, name, f"must have {n} entries", None))
        elif required:
            problems.append(_problem(loc, None, name, "field required", None))
    if problems:
        raise ValidationError.from_exception_data(cls.__name__, problems)
    rows = [{name: (None if v is None else v[i]) for name, v in fields.items()} for i in range(n)]
    return [cls.model_construct(**row) for row in rows]


def _problem(loc: tuple[str | int, ...], i: int | None, name: str, text: str, value: Any) -> InitErrorDetails:
    where = (*loc, name) if i is None else (*loc, i, name)
    return InitErrorDetails(type="value_error", loc=where, input=value, ctx={"error": ValueError(text)})
