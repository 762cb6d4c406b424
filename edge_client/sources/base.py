"""The seam between a source and the sensor's perception stage."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from api.camera import Extrinsics, Intrinsics
from api.messages import Feedback, PersonPercept


@dataclass
class SourceFrame:
    """One captured frame, as the source delivers it.

    `payload` is source-specific raw observation (candidates, heatmaps, an image …) that only the
    matching Perception understands; it never leaves the sensor process.
    """

    frame_index: int
    capture_time_s: float  # sensor clock, seconds
    payload: Any
    source_frame: int = -1  # frame number inside a recording (Shelf frame), -1 live
    extra: dict[str, Any] = field(default_factory=dict)


class Source(Protocol):
    intrinsics: Intrinsics
    extrinsics_guess: Extrinsics | None
    nominal_rate_hz: float

    def frames(self) -> Iterator[SourceFrame]:
        """Frames paced in real time (blocks until each capture time); ends when the source ends."""
        ...

    def close(self) -> None: ...


class Perception(Protocol):
    """Turns a source frame (and the freshest feedback, if any) into person percepts."""

    def perceive(self, frame: SourceFrame, feedback: Feedback | None) -> list[PersonPercept]: ...
