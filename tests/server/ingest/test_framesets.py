"""FrameSync: grouping by capture time with different rates, missing, late and leaving sensors."""

from __future__ import annotations

import pytest
from server_factories import view as make_view

from server.ingest.framesets import SPREAD_MARGIN_S, SPREAD_WINDOW, Added, FrameSync

WINDOW_S = 0.067
WAIT_S = 0.03


T0_S = 100.0  # tests speak in times relative to T0_S so warm-up frames can be "negative"


def view(sensor_id: str, capture_s: float, arrival_s: float, frame_index: int = 0):
    return make_view(sensor_id, T0_S + capture_s, T0_S + arrival_s, frame_index)


class Shifted:
    """FrameSync with its clock shifted by T0_S."""

    def __init__(self) -> None:
        self.sync = FrameSync(WINDOW_S, WAIT_S, active_timeout_s=1.0)

    def add(self, v, now_s: float) -> Added:
        return self.sync.add(v, T0_S + now_s)

    def poll(self, now_s: float) -> list:
        return self.sync.poll(T0_S + now_s)

    def expect(self, sid: str, now_s: float) -> None:
        self.sync.expect(sid, T0_S + now_s)

    def remove_sensor(self, sid: str, now_s: float) -> list:
        return self.sync.remove_sensor(sid, T0_S + now_s)

    def active_sensors(self, now_s: float) -> set[str]:
        return self.sync.active_sensors(T0_S + now_s)

    @property
    def late_total(self) -> int:
        return self.sync.late_total

    @property
    def late_by_sensor(self) -> dict[str, int]:
        return self.sync.late_by_sensor


def make_sync() -> Shifted:
    return Shifted()


def sensors_of(fs) -> list[str]:
    return sorted(fs.views)


def streaming(sync: Shifted, sensor_ids: list[str], times_s: list[float]) -> list:
    """All sensors deliver each capture time, 1 ms apart; returns what was emitted."""
    emitted = []
    for t in times_s:
        for i, sid in enumerate(sensor_ids):
            now = t + 0.001 * (i + 1)
            emitted += sync.poll(now)
            emitted += sync.add(view(sid, t, now), now).emitted
    return emitted


def test_first_view_of_a_lone_sensor_is_emitted_at_once() -> None:
    sync = make_sync()
    added = sync.add(view("a", 10.0, 10.001), 10.001)
    assert [sensors_of(f) for f in added.emitted] == [["a"]]
    assert added.frameset_id == added.emitted[0].frameset_id == 0
    assert added.emitted[0].capture_time_s == T0_S + 10.0


def test_emits_when_every_active_sensor_has_a_view() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [-0.033, 0.0])
    first = sync.add(view("a", 0.033, 0.034), 0.034)
    assert first.emitted == []
    second = sync.add(view("b", 0.034, 0.036), 0.036)
    fs = second.emitted[-1]
    assert sensors_of(fs) == ["a", "b"]
    assert fs.capture_time_s == pytest.approx(T0_S + 0.034)
    assert fs.late_sensor_ids == ()
    assert second.frameset_id == first.frameset_id == fs.frameset_id


def test_missing_sensor_without_a_measured_spread_times_out_after_max_wait() -> None:
    sync = make_sync()
    sync.expect("a", 0.0)
    sync.expect("b", 0.0)
    streaming(sync, ["a"], [0.0, 0.033])  # b announced, never streamed: no spread known
    added = sync.add(view("a", 0.067, 0.068), 0.068)
    assert added.frameset_id not in [fs.frameset_id for fs in added.emitted]  # still open
    assert sync.sync.deadline_s() == pytest.approx(T0_S + 0.068 + WAIT_S)
    assert sync.poll(0.068 + WAIT_S - 0.005) == []
    (fs,) = sync.poll(0.068 + WAIT_S + 0.001)
    assert sensors_of(fs) == ["a"]
    assert fs.late_sensor_ids == ("b",)


def test_a_missing_sensor_is_waited_for_its_usual_spread_not_max_wait() -> None:
    sync = make_sync()
    assert sync.sync.deadline_s() is None
    streaming(sync, ["a", "b"], [k / 30 for k in range(10)])  # b always 1 ms after a
    assert sync.sync.deadline_s() is None  # both views came in: emitted, nothing open
    sync.add(view("a", 0.333, 0.334), 0.334)  # b skipped this frame
    deadline = sync.sync.deadline_s()
    assert deadline is not None
    assert T0_S + 0.334 + 0.001 + SPREAD_MARGIN_S <= deadline < T0_S + 0.334 + WAIT_S / 2
    assert sync.sync.poll(deadline - 1e-4) == []
    (fs,) = sync.sync.poll(deadline)
    assert sensors_of(fs) == ["a"] and fs.late_sensor_ids == ("b",)
    assert sync.sync.deadline_s() is None


def test_a_sensor_that_arrives_later_is_waited_for_longer() -> None:
    sync = make_sync()
    emitted = []
    for k in range(12):  # b's views come 12 ms after a's
        t = k / 30
        emitted += sync.add(view("a", t, t + 0.001), t + 0.001).emitted
        emitted += sync.poll(t + 0.013)
        emitted += sync.add(view("b", t, t + 0.013), t + 0.013).emitted
    assert sorted(len(fs.views) for fs in emitted[2:]) == [2] * (len(emitted) - 2)
    sync.add(view("a", 0.4, 0.401), 0.401)
    deadline = sync.sync.deadline_s()
    assert deadline is not None and deadline >= T0_S + 0.401 + 0.012


def test_a_stalled_sensor_raises_its_own_wait() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [k / 30 for k in range(10)])
    sync.add(view("a", 0.333, 0.334), 0.334)
    short_s = sync.sync.deadline_s() - (T0_S + 0.334)
    (fs,) = sync.poll(0.334 + short_s)
    sync.add(view("b", 0.333, 0.354), 0.354)  # 20 ms after a: too late for that frameset
    sync.add(view("a", 0.367, 0.368), 0.368)
    assert sync.sync.deadline_s() - (T0_S + 0.368) > short_s
    sync.add(view("b", 0.367, 0.369), 0.369)
    # A second of punctual views later the stall is forgotten.
    times = [0.4 + k / 30 for k in range(SPREAD_WINDOW)]
    streaming(sync, ["a", "b"], times)
    t = times[-1] + 1 / 30
    sync.add(view("a", t, t + 0.001), t + 0.001)
    assert sync.sync.deadline_s() - (T0_S + t + 0.001) == pytest.approx(short_s)


def test_a_half_rate_sensor_is_not_waited_for_between_its_frames() -> None:
    sync = make_sync()
    for k in range(13):  # a at 30 Hz, b at 15 Hz (even frames), views 1-2 ms after capture
        t = k / 30
        sync.add(view("a", t, t + 0.001, k), t + 0.001)
        if k % 2 == 0:
            sync.add(view("b", t, t + 0.002, k), t + 0.002)
    # An odd instant: b has no frame there, a's view goes at once.
    added = sync.add(view("a", 13 / 30, 13 / 30 + 0.001, 13), 13 / 30 + 0.001)
    assert [sensors_of(fs) for fs in added.emitted][-1] == ["a"]
    assert sync.sync.deadline_s() is None
    # An even instant: b is waited for.
    assert sync.add(view("a", 14 / 30, 14 / 30 + 0.001, 14), 14 / 30 + 0.001).emitted == []
    (fs,) = sync.add(view("b", 14 / 30, 14 / 30 + 0.002, 14), 14 / 30 + 0.002).emitted
    assert sensors_of(fs) == ["a", "b"]


def test_a_sensor_that_skips_frames_is_still_waited_for_at_every_instant() -> None:
    sync = make_sync()
    for k in range(20):  # b at 30 Hz but missing every third frame (a loaded sensor)
        t = k / 30
        sync.add(view("a", t, t + 0.001, k), t + 0.001)
        if k % 3:
            sync.add(view("b", t, t + 0.002, k), t + 0.002)
        sync.poll(t + 0.031)
    for k in (20, 22, 23):  # after a skip too, b is due at the very next instant
        t = k / 30
        assert sync.add(view("a", t, t + 0.001, k), t + 0.001).emitted == []
        (fs,) = sync.add(view("b", t, t + 0.002, k), t + 0.002).emitted
        assert sensors_of(fs) == ["a", "b"]
        sync.poll(t + 0.031)
    assert sync.late_total == 0


def test_late_view_is_dropped_and_counted_without_revisions() -> None:
    sync = make_sync()
    sync.sync.revise_late = False
    streaming(sync, ["a", "b"], [0.0, 0.033])
    late_before = sync.late_total
    sync.add(view("a", 0.067, 0.068), 0.068)
    (fs,) = sync.poll(0.1)
    late = sync.add(view("b", 0.068, 0.101), 0.101)  # b's view for that instant, after the timeout
    assert late.frameset_id is None and late.emitted == []
    assert sync.late_total == late_before + 1 and sync.late_by_sensor["b"] >= 1
    # b's next frame is on time again and pairs with a's next frame
    sync.add(view("a", 0.100, 0.101), 0.101)
    added = sync.add(view("b", 0.100, 0.102), 0.102)
    assert sensors_of(added.emitted[-1]) == ["a", "b"]
    assert added.emitted[-1].frameset_id == fs.frameset_id + 1


def test_late_views_of_the_instant_just_emitted_form_a_revision() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b", "c"], [0.0, 0.033])
    late0, revised0 = sync.late_total, sync.sync.revised_total
    sync.add(view("a", 0.067, 0.068), 0.068)
    (fs,) = sync.poll(0.1)  # b and c stalled: a's view goes alone
    assert sensors_of(fs) == ["a"] and fs.late_sensor_ids == ("b", "c")
    first = sync.add(view("b", 0.066, 0.101), 0.101)
    assert first.emitted == [] and first.frameset_id == fs.frameset_id + 1  # waits for c
    second = sync.add(view("c", 0.067, 0.102), 0.102)
    (rev,) = second.emitted
    assert sensors_of(rev) == ["b", "c"] and rev.late_sensor_ids == ()
    assert rev.capture_time_s == fs.capture_time_s  # same instant, never earlier (b's is 0.066)
    assert sync.late_total == late0 and sync.sync.revised_total == revised0 + 2
    # a's own view is never revised, and the next instant pairs as usual
    assert sync.add(view("a", 0.067, 0.103), 0.103).frameset_id is None
    streaming(sync, ["a", "b", "c"], [0.1])
    added = sync.add(view("a", 0.133, 0.134), 0.134)
    assert added.frameset_id == rev.frameset_id + 2


def test_late_view_is_dropped_once_a_newer_instant_is_open() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [0.0, 0.033])
    sync.add(view("a", 0.067, 0.068), 0.068)
    sync.poll(0.1)
    sync.add(view("a", 0.100, 0.101), 0.101)  # a's next instant is being collected
    late = sync.add(view("b", 0.067, 0.102), 0.102)
    assert late.frameset_id is None and sync.late_by_sensor["b"] == 1


def test_view_older_than_last_frameset_is_late() -> None:
    sync = make_sync()
    sync.add(view("a", 1.0, 1.0), 1.0)
    added = sync.add(view("a", 0.9, 1.01), 1.01)
    assert added.frameset_id is None and sync.late_total == 1


def test_different_rates_keep_every_fast_view_and_pair_the_slow_one() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [-0.2, -0.133, -0.067])  # both known, b at 15 Hz
    late_before = sync.late_total
    emitted = []
    now = 0.0
    for k in range(12):  # a at 30 Hz, b at 15 Hz, views arrive 2 ms after capture
        t = k / 30
        now = t + 0.002
        emitted += sync.poll(now)
        emitted += sync.add(view("a", t, now, k), now).emitted
        if k % 2 == 0:
            emitted += sync.add(view("b", t + 0.001, now + 0.001, k), now + 0.001).emitted
    emitted += sync.poll(now + 1.0)
    a_frames = [fs.views["a"].percepts.frame_index for fs in emitted if "a" in fs.views]
    assert a_frames == list(range(12))  # nothing of the fast sensor lost or reordered
    paired = [fs for fs in emitted if "b" in fs.views]
    assert len(paired) == 6
    for fs in paired:  # b always joins a's view of the same instant
        assert fs.views["a"].percepts.frame_index == fs.views["b"].percepts.frame_index
    assert sync.late_total == late_before


def test_views_outside_the_window_do_not_share_a_frameset() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [-0.033, 0.0])
    sync.add(view("a", 0.04, 0.041), 0.041)
    added = sync.add(view("b", 0.04 + WINDOW_S + 0.01, 0.2), 0.2)
    assert [sensors_of(f) for f in added.emitted][0] == ["a"]
    assert all(max(v.percepts.capture_time_s for v in f.views.values())
               - min(v.percepts.capture_time_s for v in f.views.values()) <= WINDOW_S
               for f in added.emitted)


def test_sensor_that_disconnects_is_no_longer_waited_for() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [-0.033, 0.0])
    assert sync.add(view("a", 0.033, 0.034), 0.034).emitted == []
    (fs,) = sync.remove_sensor("b", 0.035)
    assert sensors_of(fs) == ["a"] and fs.late_sensor_ids == ()
    assert sync.active_sensors(0.035) == {"a"}
    assert [sensors_of(f) for f in sync.add(view("a", 0.066, 0.067), 0.067).emitted] == [["a"]]


def test_silent_sensor_stops_being_expected() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [-0.033, 0.0])
    added = sync.add(view("a", 1.5, 1.5), 1.5)  # b silent for more than 1 s
    assert [sensors_of(f) for f in added.emitted] == [["a"]]


def test_second_view_of_a_sensor_closes_the_open_frameset() -> None:
    sync = make_sync()
    streaming(sync, ["a", "b"], [-0.033, 0.0])
    sync.add(view("a", 0.033, 0.0331), 0.0331)
    added = sync.add(view("a", 0.040, 0.0405), 0.0405)  # before max wait: a runs faster than nominal
    assert [sensors_of(f) for f in added.emitted] == [["a"]]
    assert added.emitted[0].late_sensor_ids == ("b",)
    assert added.frameset_id == added.emitted[0].frameset_id + 1


def test_announced_sensor_is_waited_for_before_its_first_view() -> None:
    sync = make_sync()
    sync.expect("a", 0.0)
    sync.expect("b", 0.0)
    assert sync.add(view("a", 0.5, 0.501), 0.501).emitted == []
    (fs,) = sync.add(view("b", 0.5, 0.502), 0.502).emitted
    assert sensors_of(fs) == ["a", "b"]
    assert sync.late_total == 0


def test_announced_sensor_is_waited_for_seconds_later_but_not_forever() -> None:
    from server.ingest.framesets import ANNOUNCED_TIMEOUT_S

    sync = make_sync()
    for sid in ("a", "b"):
        sync.expect(sid, 0.0)
    # replay sensors connect long before their first frame plays
    assert sync.add(view("a", 8.0, 8.001), 8.001).emitted == []
    (fs,) = sync.add(view("b", 8.0, 8.002), 8.002).emitted
    assert sensors_of(fs) == ["a", "b"]
    sync.expect("c", 9.0)  # connects and never streams
    assert sync.active_sensors(9.0 + ANNOUNCED_TIMEOUT_S - 0.1) >= {"c"}
    assert "c" not in sync.active_sensors(9.0 + ANNOUNCED_TIMEOUT_S + 0.1)


def test_lateness_after_a_revision_counts_from_the_instant_not_from_the_revision() -> None:
    sync = make_sync()
    times = [k / 30 for k in range(10)]
    streaming(sync, ["a", "b", "c"], times)
    t = times[-1] + 1 / 30
    sync.add(view("a", t, t + 0.001), t + 0.001)
    (alone,) = sync.poll(t + 0.001 + WAIT_S)  # b and c stalled: a's view goes alone
    assert sensors_of(alone) == ["a"]
    sync.add(view("b", t, t + 0.041), t + 0.041)  # 40 ms after a: a revision of that instant, waiting for c
    (rev,) = sync.poll(t + 0.041 + WAIT_S)
    assert sensors_of(rev) == ["b"]
    sync.add(view("c", t, t + 0.056), t + 0.056)  # 55 ms after the instant's first view (15 after b's)
    # Next instant: a and b on time, c missing. c was 55 ms late, so it is waited for max_wait, not 15 + 2 ms.
    t2 = t + 1 / 30
    sync.add(view("a", t2, t2 + 0.024), t2 + 0.024)
    sync.add(view("b", t2, t2 + 0.025), t2 + 0.025)
    assert sync.sync.deadline_s() - (T0_S + t2 + 0.024) == pytest.approx(WAIT_S, abs=1e-9)
