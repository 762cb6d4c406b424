"""A simulated camera: one camera of the deterministic simulated world, paced in real time.

All sensor processes of one simulated world must agree on its state without talking to each
other, so time is shared through a *world epoch*: an absolute time (seconds since 1970) at which
the world's time is 0. The simulated time of a capture is `capture_time_s − world_epoch_s`, and
captures fall on the grid `world_epoch_s + k / rate_hz`: every sensor at the same rate captures at
the same instants (like hardware-triggered cameras) and frame k is the same instant everywhere.
`default_world_epoch_s()` is the start of the current UTC hour — processes started within the
same hour agree by default; orchestrators (demo, bench) pass one epoch to all of them.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol

from api.camera import Extrinsics, Intrinsics
from edge_client.sources.base import SourceFrame

_EPOCH_GRID_S = 3600.0
# Frames whose world state (the people's joints) is computed in one batch: a pure function of time,
# so batching changes nothing observed; measured 0.22 → 0.03 ms per frame for 6 persons.
PREFETCH_FRAMES = 30
# The lab with walls and (moving) furniture: the world whose geometry simulated depth renders.
FURNISHED_LAB = "lab-furnished"


def default_world_epoch_s(now_s: float | None = None) -> float:
    """floor(now / 1 h) · 1 h: the start of the current UTC hour."""
    t = time.time() if now_s is None else now_s
    return math.floor(t / _EPOCH_GRID_S) * _EPOCH_GRID_S


class SimWorld(Protocol):
    """What the source needs of edge_client.sim's World."""

    cameras: Any  # camera_id -> camera with .intrinsics and .T_world_camera (4×4)

    def observe(self, camera_id: str, t: float, frame_index: int) -> Any: ...


def make_world(scene: str, n_persons: int, seed: int, n_cameras: int | None) -> SimWorld:
    """The simulator's World for a scene name (imported lazily: the simulator is heavy)."""
    from edge_client.sim.world import World  # noqa: PLC0415 - optional heavy dependency

    kwargs: dict[str, Any] = {}
    if n_cameras is not None:
        kwargs["n_cameras"] = n_cameras
    if scene == FURNISHED_LAB:
        from edge_client.sim.furniture import FurnishedLab  # noqa: PLC0415

        return FurnishedLab(n_persons, seed, **kwargs)
    return World(scene, n_persons=n_persons, seed=seed, **kwargs)  # type: ignore[no-any-return]


class SimSource:
    """Frames of one simulated camera; payload = the observation's top-down candidates.

    Ground truth never goes into the payload: `SourceFrame.extra["observation"]` holds the whole
    observation (with its ground truth) for benchmarks, and `extra["sim_time_s"]` the world time.

    `depth=True` makes it an RGB-D camera: `clouds` (edge_client.perception.cloud.CloudMaker)
    renders the world's static geometry into semantic clouds; it needs a world with true static
    boxes (sim:lab-furnished).
    """

    def __init__(
        self,
        scene: str,
        camera_id: str,
        n_persons: int = 6,
        seed: int = 1,
        rate_hz: float = 30.0,
        t0: float | None = None,
        world_epoch_s: float | None = None,
        n_cameras: int | None = None,
        world: SimWorld | None = None,
        clock: Callable[[], float] = time.time,
        depth: bool = False,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.world = world if world is not None else make_world(scene, n_persons, seed, n_cameras)
        if camera_id not in self.world.cameras:
            known = ", ".join(sorted(self.world.cameras))
            raise ValueError(f"scene {scene!r} has no camera {camera_id!r}; it has: {known}")
        self.scene = scene
        self.camera_id = camera_id
        camera = self.world.cameras[camera_id]
        self.intrinsics: Intrinsics = camera.intrinsics
        self.extrinsics_guess: Extrinsics | None = Extrinsics.from_matrix(camera.T_world_camera)
        self.clouds: Any = None
        if depth:
            if not hasattr(self.world, "static_boxes_at"):
                raise ValueError(f"scene {scene!r} has no static geometry to render depth from; "
                                 f"use sim:{FURNISHED_LAB}")
            from edge_client.sim.depth import SimRGBD  # noqa: PLC0415

            self.clouds = SimRGBD(self.world, camera_id)  # type: ignore[arg-type]
        self.nominal_rate_hz = rate_hz
        self._clock = clock
        now_s = clock()
        self.world_epoch_s = default_world_epoch_s(now_s) if world_epoch_s is None else world_epoch_s
        start_s = now_s if t0 is None else t0
        # The first grid instant at or after t0 (and not before the epoch: a future epoch is waited for).
        self._first_tick = max(0, math.ceil((start_s - self.world_epoch_s) * rate_hz - 1e-9))
        self.skipped_frames = 0
        # Half a period: the render of frame k+1 falls between frame k's perception and k+1's instant.
        self.render_lead_s = 0.5 / rate_hz
        self._closed = threading.Event()

    def capture_time_s(self, tick: int) -> float:
        return self.world_epoch_s + tick / self.nominal_rate_hz

    def sim_time_s(self, tick: int) -> float:
        return self.capture_time_s(tick) - self.world_epoch_s

    def frames(self) -> Iterator[SourceFrame]:
        """The frames on the grid, each delivered at its capture instant (never before).

        Each frame is rendered (the world's state at its capture instant, its projection and the
        simulated detector's output) `render_lead_s` ahead of that instant, and waits for it. A
        camera forms its image and a detector's output comes from the image, so on a real sensor
        none of this is the sensor daemon's work at the capture instant; done at the instant it
        was (~1 ms of a 16-camera run's 2.2 ms per frame) on the capture → percept path that the
        feedback latency measures, while the frames are between captures anyway. What is rendered
        is the same: the world is a pure function of time.
        """
        tick = self._first_tick
        prefetch = getattr(self.world, "prefetch", None)
        prefetched_end = tick
        while not self._closed.is_set():
            # A capture that is a frame or more late was missed (the simulator was slow): a real
            # camera would not have taken it either.
            late_s = self._clock() - self.capture_time_s(tick)
            if late_s >= 1.0 / self.nominal_rate_hz:
                behind = math.floor(late_s * self.nominal_rate_hz)
                self.skipped_frames += behind
                tick += behind
            if not self._wait_until(self.capture_time_s(tick) - self.render_lead_s):
                return
            if prefetch is not None and not tick < prefetched_end:
                prefetch([self.sim_time_s(k) for k in range(tick, tick + PREFETCH_FRAMES)])
                prefetched_end = tick + PREFETCH_FRAMES
            capture_time_s = self.capture_time_s(tick)
            sim_time_s = self.sim_time_s(tick)
            observation = self.world.observe(self.camera_id, sim_time_s, tick)
            if not self._wait_until(capture_time_s):
                return
            yield SourceFrame(
                frame_index=tick,
                capture_time_s=capture_time_s,
                payload=list(observation.candidates),
                extra={"sim_time_s": sim_time_s, "observation": observation},
            )
            tick += 1

    def _wait_until(self, time_s: float) -> bool:
        """Sleep until the clock reads `time_s`; False when closed meanwhile."""
        wait_s = time_s - self._clock()
        return not (wait_s > 0 and self._closed.wait(wait_s))

    def close(self) -> None:
        self._closed.set()
