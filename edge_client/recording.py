"""The percept recording format: what a sensor sent, replayable as a source.

JSON lines. Line 1 is the header::

    {"format": "smartedge-percepts", "version": 1, "sensor_id": "cam0",
     "intrinsics": {...api.camera.Intrinsics...}, "extrinsics_guess": {...} | null}

and every further line is one `api.messages.Percepts` in its JSON encoding (exactly what went on
the wire in JSON, `sent_time_s` being the time it was handed to the link).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, TypeVar

from pydantic import ValidationError

from api.camera import Extrinsics, Intrinsics
from api.codec import encode
from api.messages import Encoding, Percepts

RECORDING_FORMAT = "smartedge-percepts"
RECORDING_VERSION = 1

T = TypeVar("T", Intrinsics, Extrinsics)


class RecordingError(ValueError):
    """A file that is not a percept recording; the message names the file and line."""


@dataclass(frozen=True)
class RecordingHeader:
    sensor_id: str
    intrinsics: Intrinsics
    extrinsics_guess: Extrinsics | None = None

    def to_json(self) -> str:
        return json.dumps({
            "format": RECORDING_FORMAT,
            "version": RECORDING_VERSION,
            "sensor_id": self.sensor_id,
            "intrinsics": self.intrinsics.model_dump(mode="json"),
            "extrinsics_guess": None if self.extrinsics_guess is None
            else self.extrinsics_guess.model_dump(mode="json"),
        })


class PerceptRecorder:
    """Appends percepts to a recording; use as a context manager or call `close()`."""

    def __init__(self, path: str | Path, header: RecordingHeader) -> None:
        self.path = Path(path)
        self._file: IO[str] = self.path.open("w", encoding="utf-8")
        self._file.write(header.to_json() + "\n")
        self.count = 0

    def write(self, percepts: Percepts) -> None:
        self._file.write(str(encode(percepts, Encoding.json)) + "\n")
        self.count += 1

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> PerceptRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def read_header(path: str | Path) -> RecordingHeader:
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: recording not found")
    with p.open(encoding="utf-8") as f:
        return _parse_header(p, f.readline())


def iter_percepts(path: str | Path) -> Iterator[Percepts]:
    """The recorded percepts in file order (the header is checked, then skipped)."""
    p = Path(path)
    with p.open(encoding="utf-8") as f:
        _parse_header(p, f.readline())
        for line_no, line in enumerate(f, start=2):
            if not line.strip():
                continue
            try:
                yield Percepts.model_validate_json(line)
            except ValidationError as e:
                first = e.errors()[0]
                loc = ".".join(str(x) for x in first["loc"])
                raise RecordingError(f"{p}:{line_no}: not a percepts line: {loc}: {first['msg']}") from None


def _parse_header(p: Path, line: str) -> RecordingHeader:
    try:
        doc = json.loads(line)
    except json.JSONDecodeError:
        raise RecordingError(f"{p}:1: header is not JSON (is this a percept recording?)") from None
    if not isinstance(doc, dict) or doc.get("format") != RECORDING_FORMAT:
        raise RecordingError(f"{p}:1: header 'format' must be {RECORDING_FORMAT!r}")
    if doc.get("version") != RECORDING_VERSION:
        raise RecordingError(f"{p}:1: recording version {doc.get('version')!r} is not supported "
                             f"(this software reads version {RECORDING_VERSION})")
    for name in ("sensor_id", "intrinsics"):
        if name not in doc:
            raise RecordingError(f"{p}:1: header is missing field {name!r}")
    intrinsics = _header_field(p, Intrinsics, doc["intrinsics"], "intrinsics")
    ext = doc.get("extrinsics_guess")
    extrinsics = None if ext is None else _header_field(p, Extrinsics, ext, "extrinsics_guess")
    return RecordingHeader(str(doc["sensor_id"]), intrinsics, extrinsics)


def _header_field(p: Path, cls: type[T], raw: object, name: str) -> T:
    try:
        return cls.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(x) for x in (name, *first["loc"]))
        raise RecordingError(f"{p}:1: header field {loc}: {first['msg']}") from None
