"""Typed input and output of the fusion pipeline (the seam between ingest and the maths)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from api.camera import CameraModel
from api.messages import Feedback, Percepts
from api.rest import SceneState


@dataclass(frozen=True)
class View:
    """One sensor's percepts inside a frameset."""

    sensor_id: str
    percepts: Percepts
    arrival_time_s: float  # server clock


@dataclass(frozen=True)
class Frameset:
    """Percepts of several sensors captured at (about) the same time."""

    frameset_id: int
    capture_time_s: float  # reference capture time (the newest view's)
    views: Mapping[str, View]
    late_sensor_ids: tuple[str, ...] = ()  # expected sensors whose view did not make it in time


@dataclass
class FusionOutput:
    scene: SceneState
    feedback: dict[str, Feedback] = field(default_factory=dict)  # by sensor id
    fusion_ms: float = 0.0  # wall time of process(), ms
    # CPU time of the calling thread in process(), ms: on a loaded machine wall time also counts
    # the waits for a core (and for the GIL in the server); this does not.
    fusion_cpu_ms: float = 0.0


class Pipeline(Protocol):
    """Turns one frameset into the fused scene and one feedback message per sensor in it."""

    def process(
        self,
        frameset: Frameset,
        cameras: Mapping[str, CameraModel],
        pipeline_delay_s: Mapping[str, float],
        now_s: float,
    ) -> FusionOutput: ...
