"""FrameSync: groups views of several sensors into framesets by capture time.

Pure and clock-free: every call gets `now_s` (server clock, the same clock as `View.arrival_time_s`).

One frameset is open at a time and holds at most one view per sensor, all within
`window_s` of each other. It is emitted when every *due* sensor has a view in it, at its deadline,
or when a sensor already in it delivers its next view. A sensor is due when it is *active*
(delivered a view within `active_timeout_s`) and, from its measured capture period, has a frame at
this instant (a 15 Hz sensor is not waited for on the 30 Hz instants between its frames). The
deadline adapts too: each sensor's *spread* — how long after a frameset's first view its own view
arrives — is kept over its last `SPREAD_WINDOW` views (a view that came too late counts with its
lateness); the frameset waits for the largest recent spread among the due sensors still missing,
plus a margin, never longer than `max_wait_s`, and `max_wait_s` for a sensor with fewer than
`SPREAD_MIN_SAMPLES` spreads. A sensor that skipped a frame therefore costs the others its usual
spread (a few ms on a quiet machine), not the whole `max_wait_s`; one that was late even once in
the last second is waited for as long as it took then. (Mean + 4 deviations, RFC 6298 style, was
tried first: on the loaded 16-sensor bench its tails cut more views than they saved time.) Spreads
are relative to the first view, so a stall of the whole machine shifts every arrival and shortens
no wait.

A view joins the open frameset only if it is nearer to it than to its own sensor's or the
others' next frame (half a capture period). Views
captured at or before the last emitted frameset are late and dropped (counted), as are views of a
sensor that the last frameset waited for in vain and that are closer to that frameset's time than
to the sensor's next frame — unless `revise_late` is on: then the late views of the instant just
emitted, while no newer frameset is open, are collected into a *revision* — a frameset of only
those views at the same capture time (never earlier), emitted by the same rules. The pipeline
folds them into its tracks as a second measurement of that instant (a Kalman update at Δt = 0),
so nothing is counted twice and time never runs backwards.

Why: the live Shelf bench (5 sensor processes + backend on 2 loaded cores) had sensors stall
50–300 ms; the first view of an instant then timed out alone and the other four were dropped:
14 of 149 scored frames fused from one view (PCP 3.6 on those, 100.0 on the 125 complete ones).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from server.fusion.types import Frameset, View

# Smoothing of the per-sensor capture period estimate (exponential moving average weight).
_PERIOD_EMA = 0.2
# How long an announced sensor (hello, no view yet) is waited for.
ANNOUNCED_TIMEOUT_S = 15.0
# Arrival spreads kept per sensor (about 1 s at 30 Hz), and how many before they shorten a wait.
SPREAD_WINDOW = 30
SPREAD_MIN_SAMPLES = 5
SPREAD_MARGIN_S = 0.002  # scheduling jitter of the server's own loop on top of the largest spread


@dataclass
class _Open:
    frameset_id: int
    first_arrival_s: float
    views: dict[str, View] = field(default_factory=dict)
    # A revision: the sensors already fused at this instant, and the time it was fused at.
    fused: frozenset[str] = frozenset()
    fused_time_s: float | None = None
    tolerance_s: float | None = None  # of its views' sensors, cached until the next view joins

    def capture_times(self) -> list[float]:
        return [v.percepts.capture_time_s for v in self.views.values()]


@dataclass
class _SensorTrack:
    last_arrival_s: float
    last_capture_s: float
    period_s: float | None = None
    # Recent capture intervals: their minimum is the capture period even when frames were skipped
    # (a skip lengthens an interval, never shortens one), unlike the smoothed `period_s`.
    intervals_s: deque[float] = field(default_factory=lambda: deque(maxlen=SPREAD_WINDOW))
    # Recent arrivals after their frameset's first view (s).
    spreads_s: deque[float] = field(default_factory=lambda: deque(maxlen=SPREAD_WINDOW))
    # Kept up to date per view (they are read several times per view, for every sensor).
    interval_min_s: float | None = None  # None until SPREAD_MIN_SAMPLES intervals
    wait_max_s: float | None = None  # None until SPREAD_MIN_SAMPLES spreads

    def add_interval(self, interval_s: float) -> None:
        self.intervals_s.append(interval_s)
        if len(self.intervals_s) >= SPREAD_MIN_SAMPLES:
            self.interval_min_s = min(self.intervals_s)

    def add_spread(self, spread_s: float) -> None:
        self.spreads_s.append(spread_s)
        if len(self.spreads_s) >= SPREAD_MIN_SAMPLES:
            self.wait_max_s = max(self.spreads_s) + SPREAD_MARGIN_S

    def wait_s(self) -> float | None:
        """How long after a frameset's first view this sensor's view is still worth waiting for."""
        return self.wait_max_s


@dataclass(frozen=True)
class Added:
    """Result of `FrameSync.add`: the framesets now complete, and where the view went."""

    emitted: list[Frameset]
    frameset_id: int | None  # the frameset the view joined; None when it was dropped as late


class FrameSync:
    def __init__(
        self, window_s: float, max_wait_s: float, active_timeout_s: float = 1.0, revise_late: bool = True
    ) -> None:
        self.window_s = window_s
        self.max_wait_s = max_wait_s
        self.active_timeout_s = active_timeout_s
        self.revise_late = revise_late
        self.late_total = 0
        self.revised_total = 0  # late views fused in a revision of their instant
        self.late_by_sensor: dict[str, int] = {}
        self._next_id = 0
        self._open: _Open | None = None
        self._tracks: dict[str, _SensorTrack] = {}
        self._last_emitted_s: float | None = None
        self._last_missing: frozenset[str] = frozenset()
        self._last_fused: frozenset[str] = frozenset()  # sensors fused at the last emitted instant
        self._last_times: list[float] = []  # their capture times
        self._last_first_arrival_s: float | None = None  # of the last emitted frameset
        self._now_s = float("-inf")  # the latest clock reading given to any call

    def add(self, view: View, now_s: float) -> Added:
        sid, t = view.sensor_id, view.percepts.capture_time_s
        self._now_s = max(self._now_s, now_s)
        self._track(sid, t, now_s)
        emitted: list[Frameset] = []
        if self._is_late(sid, t):
            if self._last_first_arrival_s is not None and sid in self._last_missing:
                # Waited for in vain: its lateness counts, so next time it is waited for longer.
                self._tracks[sid].add_spread(min(now_s - self._last_first_arrival_s, self.max_wait_s))
            if not self._revises(sid, t):
                self._count_late(sid)
                return Added(emitted, None)
            if self._open is None:
                assert self._last_emitted_s is not None
                self._open = _Open(self._new_id(), now_s, fused=self._last_fused,
                                   fused_time_s=self._last_emitted_s)
            self._open.views[sid] = view
            self._open.tolerance_s = None
            self.revised_total += 1
            frameset_id = self._open.frameset_id
            if not self._waiting_for(now_s):
                emitted.append(self._emit(now_s))
            return Added(emitted, frameset_id)
        if self._open is not None and not self._fits(self._open, sid, t):
            if t < min(self._open.capture_times()) - self.window_s:
                self._count_late(sid)  # older than the frameset being built and out of its window
                return Added(emitted, None)
            emitted.append(self._emit(now_s))
        if self._open is None:
            self._open = _Open(self._new_id(), now_s)
        self._open.views[sid] = view
        self._open.tolerance_s = None
        self._tracks[sid].add_spread(now_s - self._open.first_arrival_s)
        frameset_id = self._open.frameset_id
        if not self._waiting_for(now_s):
            emitted.append(self._emit(now_s))
        return Added(emitted, frameset_id)

    def expect(self, sensor_id: str, now_s: float) -> None:
        """A sensor announced itself (hello): wait for it like for one that just sent a view."""
        self._now_s = max(self._now_s, now_s)
        tr = self._tracks.get(sensor_id)
        if tr is None:
            self._tracks[sensor_id] = _SensorTrack(now_s, float("-inf"))
        else:
            tr.last_arrival_s = now_s

    def poll(self, now_s: float) -> list[Frameset]:
        """Emit the open frameset when it waited long enough or nobody else is due."""
        self._now_s = max(self._now_s, now_s)
        if self._open is None:
            return []
        deadline_s = self.deadline_s()
        assert deadline_s is not None
        if now_s >= deadline_s or not self._waiting_for(now_s):
            return [self._emit(now_s)]
        return []

    def deadline_s(self) -> float | None:
        """The time (server clock) by which `poll` emits the open frameset even if views are missing;
        None when nothing is open. The hub polls exactly then instead of on a fixed tick.

        First view + the largest wait (spread estimate) of the due sensors still missing, at most
        `max_wait_s`; `max_wait_s` when one of them has no estimate yet."""
        if self._open is None:
            return None
        longest_s = self.max_wait_s
        waits = [self._tracks[sid].wait_s() for sid in self._waiting_for(self._now_s)]
        if waits and None not in waits:
            longest_s = min(longest_s, max(w for w in waits if w is not None))
        return self._open.first_arrival_s + longest_s

    def remove_sensor(self, sensor_id: str, now_s: float) -> list[Frameset]:
        """A sensor disconnected: stop waiting for it (its view already in the open frameset stays)."""
        self._now_s = max(self._now_s, now_s)
        self._tracks.pop(sensor_id, None)
        return self.poll(now_s)

    def active_sensors(self, now_s: float) -> set[str]:
        return self._expected(now_s)

    def _expected(self, now_s: float) -> set[str]:
        # A sensor that announced itself and has not streamed yet is about to: it stays expected
        # for `ANNOUNCED_TIMEOUT_S`. (With `active_timeout_s` alone, replaying sensors that connect
        # seconds before their first frame were not waited for: the live Shelf bench fused its
        # first frame as five single-view framesets.)
        return {sid for sid, tr in self._tracks.items()
                if now_s - tr.last_arrival_s <= (
                    ANNOUNCED_TIMEOUT_S if tr.last_capture_s == float("-inf") else self.active_timeout_s)}

    def _waiting_for(self, now_s: float) -> set[str]:
        """The due sensors the open frameset still lacks (fused ones count as present in a revision)."""
        assert self._open is not None
        open_ = self._open
        instant_s = max(open_.capture_times())
        if open_.fused_time_s is not None:
            instant_s = max(instant_s, open_.fused_time_s)
        missing = self._expected(now_s) - (open_.views.keys() | open_.fused)
        if not missing:
            return missing
        if open_.tolerance_s is None:
            open_.tolerance_s = self._tolerance_s(list(open_.views))
        tolerance_s = open_.tolerance_s
        return {sid for sid in missing if self._has_frame_at(sid, instant_s, tolerance_s)}

    def _has_frame_at(self, sid: str, instant_s: float, tolerance_s: float) -> bool:
        """Whether the sensor's next capture (last + its shortest recent capture interval) can join
        a frameset at `instant_s` (within its tolerance); unknown periods say yes. (The smoothed
        period grows when a sensor skips frames: on the loaded 16-sensor bench it declared 30 Hz
        sensors not due, and their views, arriving after the frameset went, were dropped late.)"""
        tr = self._tracks[sid]
        if tr.interval_min_s is None or tr.last_capture_s == float("-inf"):
            return True
        if tr.period_s is not None:  # the frameset's tolerance with this sensor in it
            tolerance_s = min(tolerance_s, 0.5 * tr.period_s)
        return tr.last_capture_s + tr.interval_min_s - instant_s <= tolerance_s

    def _track(self, sid: str, t: float, now_s: float) -> None:
        tr = self._tracks.get(sid)
        if tr is None:
            self._tracks[sid] = _SensorTrack(now_s, t)
            return
        dt = t - tr.last_capture_s
        if 0 < dt < float("inf"):
            tr.period_s = dt if tr.period_s is None else (1 - _PERIOD_EMA) * tr.period_s + _PERIOD_EMA * dt
            tr.add_interval(dt)
        tr.last_arrival_s = now_s
        tr.last_capture_s = max(tr.last_capture_s, t)

    def _is_late(self, sid: str, t: float) -> bool:
        if self._last_emitted_s is None:
            return False
        if t <= self._last_emitted_s:
            return True
        # The last frameset was emitted without this sensor: its view for that instant is late too.
        period = self._tracks[sid].period_s or self.window_s
        return sid in self._last_missing and t - self._last_emitted_s < 0.5 * period

    def _revises(self, sid: str, t: float) -> bool:
        """A late view that belongs to the instant just emitted, which its sensor missed, while no
        newer frameset is open."""
        if not self.revise_late or sid in self._last_fused or sid not in self._tracks:
            return False
        if self._open is not None and self._open.fused_time_s != self._last_emitted_s:
            return False  # a newer instant is being collected: too late for this one
        times = self._last_times + (self._open.capture_times() if self._open is not None else [])
        sensors = [*self._last_fused, *(self._open.views if self._open is not None else ()), sid]
        return max(*times, t) - min(*times, t) <= self._tolerance_s(
            [s for s in sensors if s in self._tracks])

    def _fits(self, open_: _Open, sid: str, t: float) -> bool:
        if sid in open_.views:
            return False
        times = open_.capture_times()
        return max(*times, t) - min(*times, t) <= self._tolerance_s([sid, *open_.views])

    def _tolerance_s(self, sensor_ids: list[str]) -> float:
        """Largest capture-time span of one frameset: the window, or less when a sensor's next frame
        would be nearer (half its period), so views pair with the frame of the same instant."""
        periods = [p for sid in sensor_ids if (p := self._tracks[sid].period_s) is not None] \
            if all(sid in self._tracks for sid in sensor_ids) else []
        return min([self.window_s, *(0.5 * p for p in periods)])

    def _emit(self, now_s: float) -> Frameset:
        assert self._open is not None
        open_ = self._open
        views = open_.views
        reference_s = max(v.percepts.capture_time_s for v in views.values())
        if open_.fused_time_s is not None:  # a revision: never earlier than what was fused
            reference_s = max(reference_s, open_.fused_time_s)
        fused = open_.fused | views.keys()
        missing = tuple(sorted(self._waiting_for(now_s)))  # due, not here: waited for in vain
        frameset = Frameset(frameset_id=open_.frameset_id, capture_time_s=reference_s,
                            views=dict(views), late_sensor_ids=missing)
        self._open = None
        if open_.fused_time_s is None:  # a revision keeps its instant's first arrival: lateness counts from it
            self._last_first_arrival_s = open_.first_arrival_s
        self._last_times = (self._last_times if open_.fused_time_s is not None else []) + open_.capture_times()
        self._last_fused = frozenset(fused)
        self._last_emitted_s = reference_s
        self._last_missing = frozenset(missing)
        return frameset

    def _new_id(self) -> int:
        fid = self._next_id
        self._next_id += 1
        return fid

    def _count_late(self, sid: str) -> None:
        self.late_total += 1
        self.late_by_sensor[sid] = self.late_by_sensor.get(sid, 0) + 1
