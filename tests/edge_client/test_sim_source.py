"""SimSource: grid-aligned capture times from a shared world epoch, candidates as payload."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from edge_samples import EXTRINSICS, INTRINSICS

from edge_client.perception.candidates import TopDownCandidates
from edge_client.sources.sim import SimSource, default_world_epoch_s


@dataclass
class FakeCamera:
    intrinsics: Any = INTRINSICS
    T_world_camera: Any = field(default_factory=lambda: np.asarray(EXTRINSICS.T_world_camera))


@dataclass
class FakeObservation:
    candidates: list[TopDownCandidates]
    t_s: float
    gt_xyz_world_m: Any = None


class FakeWorld:
    def __init__(self) -> None:
        self.cameras = {"cam_0": FakeCamera(), "cam_1": FakeCamera()}
        self.calls: list[tuple[str, float, int]] = []

    def observe(self, camera_id: str, t: float, frame_index: int) -> FakeObservation:
        self.calls.append((camera_id, t, frame_index))
        cand = TopDownCandidates(np.array([0.0, 0, 10, 10]), 0.9, np.zeros((17, 2, 2)), np.ones((17, 2)))
        return FakeObservation([cand], t, gt_xyz_world_m=np.zeros((1, 19, 3)))


def take(source: SimSource, n: int) -> list[Any]:
    return [f for f, _ in take_timed(source, n)]


def take_timed(source: SimSource, n: int) -> list[tuple[Any, float]]:
    """n frames, each with the wall time (time.time(), s) at which the consumer received it."""
    out = []
    for f in source.frames():
        out.append((f, time.time()))
        if len(out) == n:
            source.close()
    return out


def test_frames_sit_on_the_epoch_grid_and_are_paced() -> None:
    world = FakeWorld()
    epoch_s = time.time() - 100.0
    source = SimSource("room", "cam_1", rate_hz=50.0, world_epoch_s=epoch_s, world=world)
    assert source.intrinsics == INTRINSICS and source.extrinsics_guess == EXTRINSICS
    timed = take_timed(source, 6)
    frames = [f for f, _ in timed]
    # Paced: no frame reaches the consumer before its capture instant (the first one lies in the
    # future when the source is made). Judged on the capture times produced, not on how fast they
    # arrived: a loaded machine may deliver late, and then the source skips to the newest instant.
    assert all(received_s >= f.capture_time_s for f, received_s in timed), "never delivered early"
    ticks = [f.frame_index for f in frames]
    gaps = np.diff(ticks)
    assert (gaps >= 1).all(), ticks
    assert int((gaps - 1).sum()) == source.skipped_frames, "every missed instant is counted"
    # Relative to the epoch: pytest.approx's relative tolerance on absolute times (~1.7e9 s) is ~30 min.
    assert [f.capture_time_s - epoch_s for f in frames] == pytest.approx([k / 50.0 for k in ticks], abs=1e-6)
    assert [c[1] for c in world.calls] == pytest.approx([f.capture_time_s - epoch_s for f in frames], abs=1e-9)
    assert all(c[0] == "cam_1" and c[2] == f.frame_index for c, f in zip(world.calls, frames, strict=True))
    assert all(isinstance(f.payload[0], TopDownCandidates) for f in frames)
    assert frames[0].extra["observation"].gt_xyz_world_m is not None, "ground truth stays in extra"


def test_a_late_source_skips_to_the_newest_instant_and_keeps_the_grid() -> None:
    # A clock that jumps 3.5 periods ahead after the first frame: the simulator stalled.
    rate_hz, epoch_s = 50.0, 1000.0
    now_s = [epoch_s + 10.0]
    source = SimSource("room", "cam_0", rate_hz=rate_hz, world_epoch_s=epoch_s, world=FakeWorld(),
                       clock=lambda: now_s[0])
    frames = source.frames()
    first = next(frames)
    assert first.capture_time_s == now_s[0] and source.skipped_frames == 0
    now_s[0] = first.capture_time_s + 3.5 / rate_hz
    second = next(frames)
    # Frames 1 and 2 were missed (a real camera would not have taken them); 3 is the newest due.
    assert second.frame_index == first.frame_index + 3 and source.skipped_frames == 2
    assert second.capture_time_s == pytest.approx(epoch_s + second.frame_index / rate_hz, abs=1e-9)
    now_s[0] = second.capture_time_s + 1.0 / rate_hz
    third = next(frames)
    assert third.frame_index == second.frame_index + 1 and source.skipped_frames == 2, "back on pace"
    source.close()


def test_two_sensors_of_one_world_capture_the_same_instants() -> None:
    epoch_s = time.time() - 10.0
    source_a = SimSource("room", "cam_0", rate_hz=30.0, world_epoch_s=epoch_s, world=FakeWorld())
    source_b = SimSource("room", "cam_1", rate_hz=30.0, world_epoch_s=epoch_s, world=FakeWorld())
    # Step both sources in lock-step, so they run side by side as two sensor processes would.
    frames_a, frames_b = source_a.frames(), source_b.frames()
    a, b = [], []
    for _ in range(3):
        a.append(next(frames_a))
        b.append(next(frames_b))
    source_a.close()
    source_b.close()
    shared = {f.frame_index: f.capture_time_s for f in a}
    common = [f for f in b if f.frame_index in shared]
    assert common, "started within one frame period of each other"
    assert all(shared[f.frame_index] == f.capture_time_s for f in common), "bit-identical capture times"


def test_unknown_camera_and_default_epoch() -> None:
    with pytest.raises(ValueError, match="no camera 'cam_9'; it has: cam_0, cam_1"):
        SimSource("room", "cam_9", world=FakeWorld())
    assert default_world_epoch_s(7300.5) == 7200.0
    source = SimSource("room", "cam_0", world=FakeWorld())
    assert source.world_epoch_s == default_world_epoch_s()


def test_real_world_frames_have_candidates() -> None:
    source = SimSource("room", "cam_0", n_persons=3, seed=2, rate_hz=30.0, n_cameras=4)
    frames = take(source, 2)
    assert source.world.n_persons == 3
    assert all(isinstance(c, TopDownCandidates) for f in frames for c in f.payload)
    assert frames[0].extra["sim_time_s"] == pytest.approx(frames[0].capture_time_s - source.world_epoch_s)


def test_frames_are_rendered_ahead_of_their_instant_and_delivered_at_it() -> None:
    # A clock that only the source's waits move: each wait ends exactly at its deadline.
    rate_hz, epoch_s = 50.0, 1000.0
    now_s = [epoch_s + 10.0 - 0.3 / rate_hz]
    rendered_at_s: list[float] = []

    class ClockedWorld(FakeWorld):
        def observe(self, camera_id: str, t: float, frame_index: int) -> FakeObservation:
            rendered_at_s.append(now_s[0])
            return super().observe(camera_id, t, frame_index)

    source = SimSource("room", "cam_0", rate_hz=rate_hz, world_epoch_s=epoch_s, world=ClockedWorld(),
                       clock=lambda: now_s[0])

    def wait(timeout_s: float) -> bool:
        now_s[0] += timeout_s
        return False

    source._closed.wait = wait  # type: ignore[method-assign]
    frames = source.frames()
    got = [next(frames) for _ in range(4)]
    source.close()
    ticks = [f.frame_index for f in got]
    assert ticks == list(range(ticks[0], ticks[0] + 4)) and source.skipped_frames == 0
    # The first instant was nearer than the lead: rendered at once. The others: half a period ahead.
    assert rendered_at_s[0] == pytest.approx(epoch_s + 10.0 - 0.3 / rate_hz, abs=1e-9)
    leads = [f.capture_time_s - r for f, r in zip(got[1:], rendered_at_s[1:], strict=True)]
    assert leads == pytest.approx([0.5 / rate_hz] * 3, abs=1e-9)
