"""Where every simulated person is at time t: piecewise plans that are pure functions of (seed, t).

Each person's plan is a table of segments. A segment first turns on the spot from `psi0` by `dpsi`
(at TURN_RATE_RAD_S), then does its action for `T_act` seconds: walk a straight line with a
trapezoidal speed profile, stand, or sit on a seat (sit down, stay, get up). Plans are extended
lazily, always the person whose plan ends first (ties: lowest index), each person drawing from
its own generator seeded by (seed, person). The extension sequence therefore does not depend on
which times were queried, so every process building the same world gets bit-identical plans.
A new segment is accepted only if it stays on the scene's free floor and keeps clear of the other
people's already planned motion (people beyond the end of their plan are taken to stand still
there); people thus avoid furniture exactly and each other roughly.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from edge_client.sim.scenes import Scene

WALK: Final = 0
STAND: Final = 1
SIT: Final = 2

TURN_RATE_RAD_S: Final = 2.0  # ~110°/s on-the-spot turns
RAMP_S: Final = 0.6  # time to reach cruise speed from standstill (and to stop)
SIT_TRANSITION_S: Final = 1.0  # sitting down / getting up
PERSON_CLEARANCE_M: Final = 0.7  # two body radii plus a little personal space
COLLISION_DT_S: Final = 0.2
MIN_WALK_M: Final = 1.0
MAX_WALK_M: Final = 7.0
P_SIT: Final = 0.15  # chance a sitter's next action is to sit down
P_STAND: Final = 0.15
STAND_S: Final = (0.5, 4.0)
WAIT_S: Final = (0.5, 1.5)  # standing because no walk was clear of the others
SIT_S: Final = (10.0, 40.0)
PREFERRED_SPEED_M_S: Final = (1.25, 0.12)  # mean, σ (comfortable indoor walking)

# Segment table columns.
T0, TTURN, TACT, KIND, X0, Y0, DX, DY, LEN, PSI0, DPSI, D0, VCRUISE, TRAMP = range(14)
N_COLS: Final = 14


def _smoothstep(u: NDArray[np.float64]) -> NDArray[np.float64]:
    return u * u * (3.0 - 2.0 * u)


def _unit_clip(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.minimum(np.maximum(x, 0.0), 1.0)  # np.clip's dispatch costs more than the maths here


def evaluate_segments(
    rows: NDArray[np.float64], t_s: NDArray[np.float64]
) -> tuple[NDArray[np.float64], ...]:
    """State at times t_s (N,) inside segments rows (N, N_COLS) (times past the end are clamped).

    Returns xy_m (N, 2), heading_rad (N,), speed_m_s (N,), walked distance_m (N,) since the plan
    started (drives the gait phase), sit (N,) 0…1.
    """
    tau = t_s - rows[:, T0]
    t_turn = rows[:, TTURN]
    u = _unit_clip(tau / np.maximum(t_turn, 1e-9))
    heading = rows[:, PSI0] + rows[:, DPSI] * _smoothstep(u)
    T = rows[:, TACT]
    tw = np.minimum(np.maximum(tau - t_turn, 0.0), T)
    v, tr, L = rows[:, VCRUISE], rows[:, TRAMP], rows[:, LEN]
    acc = v / tr
    s = np.where(
        tw < tr,
        0.5 * acc * tw * tw,
        np.where(tw > T - tr, L - 0.5 * acc * (T - tw) ** 2, 0.5 * v * tr + v * (tw - tr)),
    )
    speed = v * _unit_clip(np.minimum(tw / tr, (T - tw) / tr))
    xy = rows[:, [X0, Y0]] + s[:, None] * rows[:, [DX, DY]]
    ts = SIT_TRANSITION_S
    sit = (rows[:, KIND] == SIT) * _smoothstep(_unit_clip(tw / ts)) * _smoothstep(
        _unit_clip((T - tw) / ts)
    )
    return xy, heading, speed, rows[:, D0] + s, sit


def segment_xy(rows: NDArray[np.float64], t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Only the floor positions xy_m (N, 2) of `evaluate_segments` (the planner's hot path)."""
    T = rows[:, TACT]
    tw = np.minimum(np.maximum(t_s - rows[:, T0] - rows[:, TTURN], 0.0), T)
    v, tr = rows[:, VCRUISE], rows[:, TRAMP]
    s = np.where(
        tw < tr,
        0.5 * (v / tr) * tw * tw,
        np.where(tw > T - tr, rows[:, LEN] - 0.5 * (v / tr) * (T - tw) ** 2, 0.5 * v * tr + v * (tw - tr)),
    )
    return rows[:, X0:Y0 + 1] + s[:, None] * rows[:, DX:DY + 1]


def _last_at_or_before(col: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.int64]:
    return np.minimum(np.maximum(np.searchsorted(col, t, side="right") - 1, 0), col.shape[0] - 1)


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class MotionPlans:
    """Lazily extended plans of `n_persons` people in `scene`; see the module docstring."""

    def __init__(self, scene: Scene, n_persons: int, seed: int, sitter: NDArray[np.bool_]) -> None:
        self.scene = scene
        self.n_persons = n_persons
        self._rngs = [np.random.default_rng([seed, 0x5EED, p]) for p in range(n_persons)]
        self._sitter = sitter & (len(scene.seats) > 0)
        self._speed = np.clip(
            np.array([r.normal(*PREFERRED_SPEED_M_S) for r in self._rngs]), 0.9, 1.6
        )
        free_ij = np.argwhere(scene.free)
        if free_ij.shape[0] == 0:
            raise ValueError(f"scene {scene.name!r} has no walkable floor")
        self._free_ij = free_ij
        self._rows = [np.zeros((64, N_COLS)) for _ in range(n_persons)]
        self._n = np.zeros(n_persons, dtype=np.int64)
        self._last = [0] * n_persons  # segment index of the latest query, per person (a cache)
        self._end = np.zeros(n_persons)
        self._end_pos = np.zeros((n_persons, 2))
        self._end_psi = np.zeros(n_persons)
        self._end_dist = np.zeros(n_persons)
        for p in range(n_persons):
            self._end_pos[p] = self._initial_position(p)
            self._end_psi[p] = self._rngs[p].uniform(-np.pi, np.pi)

    # --- queries -------------------------------------------------------------------------------

    def state(self, t_s: float | list[float]) -> tuple[NDArray[np.float64], ...]:
        """All persons at one or several times: xy_m (T·P, 2), heading_rad, speed_m_s, distance_m,
        sit (T·P,), time-major (rows t0 p0, t0 p1, …)."""
        times = [max(float(t), 0.0) for t in (t_s if isinstance(t_s, list) else [t_s])]
        self._ensure(max(times))
        rows = np.stack([self._rows[p][self._index(p, t)] for t in times for p in range(self.n_persons)])
        return evaluate_segments(rows, np.repeat(times, self.n_persons))

    def positions(self, p: int, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Planned xy_m (N, 2) of person p at times t_s (N,); beyond the plan end, its end point."""
        n = self._n[p]
        if n == 0:
            return np.broadcast_to(self._end_pos[p], (t_s.shape[0], 2)).copy()
        t = np.minimum(t_s, self._end[p])
        return segment_xy(self._rows[p][_last_at_or_before(self._rows[p][:n, T0], t)], t)

    def _index(self, p: int, t: float) -> int:
        """Index of person p's segment containing t (the last one starting at or before t)."""
        n = int(self._n[p])
        k = self._last[p]
        col = self._rows[p][:n, T0]
        # Consecutive frames almost always fall in the segment of the previous query.
        if k < n and col[k] <= t and (k + 1 == n or t < col[k + 1]):
            return k
        k = min(max(int(np.searchsorted(col, t, side="right")) - 1, 0), n - 1)
        self._last[p] = k
        return k

    def _ensure(self, t: float) -> None:
        while self._end.min() <= t:
            self._extend(int(np.argmin(self._end)))

    # --- planning ------------------------------------------------------------------------------

    def _initial_position(self, p: int) -> NDArray[np.float64]:
        rng = self._rngs[p]
        best = self._sample_free(rng)
        for _ in range(50):
            xy = self._sample_free(rng)
            d = np.linalg.norm(self._end_pos[:p] - xy, axis=-1)
            if p == 0 or d.min() >= 1.0:
                return xy
            best = xy
        return best

    def _sample_free(self, rng: np.random.Generator) -> NDArray[np.float64]:
        ij = self._free_ij[rng.integers(self._free_ij.shape[0])]
        return self.scene.grid_origin_xy_m + self.scene.cell_m * (ij + rng.random(2))

    def _segment(
        self, kind: int, t0: float, xy0: NDArray[np.float64], psi0: float, psi1: float,
        xy1: NDArray[np.float64], t_act: float, dist0: float, v: float,
    ) -> NDArray[np.float64]:
        row = np.zeros(N_COLS)
        d = xy1 - xy0
        L = float(np.linalg.norm(d))
        dpsi = _wrap(psi1 - psi0)
        row[[T0, TTURN, KIND, X0, Y0, PSI0, DPSI, D0]] = (
            t0, abs(dpsi) / TURN_RATE_RAD_S, kind, xy0[0], xy0[1], psi0, dpsi, dist0,
        )
        row[TRAMP] = 1.0
        if kind == WALK and L > 0:
            tr = min(RAMP_S, L / v)
            row[[DX, DY]] = d / L
            row[LEN], row[VCRUISE], row[TRAMP] = L, v, tr
            row[TACT] = L / v + tr
        else:
            row[TACT] = t_act
        return row

    def _path_free(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.05)) + 1)
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        return bool(self.scene.is_free(pts).all())

    def _clear_of_others(self, p: int, rows: list[NDArray[np.float64]]) -> bool:
        """No other person comes closer than PERSON_CLEARANCE_M during `rows` or, standing at their
        end point, during the rest of the others' known plans, unless the two already were that
        close at the start and the gap does not shrink (so nobody gets stuck)."""
        t0 = rows[0][T0]
        t1 = rows[-1][T0] + rows[-1][TTURN] + rows[-1][TACT]
        others = np.arange(self.n_persons) != p
        horizon = max(t1, float(self._end[others].max())) if others.any() else t1
        ts = np.arange(t0, horizon + COLLISION_DT_S, COLLISION_DT_S)
        seg = np.stack(rows)
        mine = segment_xy(seg[_last_at_or_before(seg[:, T0], ts)], np.minimum(ts, t1))
        qs = [q for q in range(self.n_persons) if q != p and self._n[q] > 0]
        if not qs:
            return True
        # All other people at all sample times in one evaluation.
        t_q = [np.minimum(ts, self._end[q]) for q in qs]
        seg_q = [self._rows[q][_last_at_or_before(self._rows[q][: self._n[q], T0], tq)]
                 for q, tq in zip(qs, t_q, strict=True)]
        theirs = segment_xy(np.concatenate(seg_q), np.concatenate(t_q)).reshape(len(qs), -1, 2)
        d = np.linalg.norm(theirs - mine[None], axis=-1)  # (Q, T)
        return not np.any((d < PERSON_CLEARANCE_M) & (d < d[:, :1] - 0.05))

    def _append(self, p: int, row: NDArray[np.float64]) -> None:
        if self._n[p] == self._rows[p].shape[0]:
            self._rows[p] = np.concatenate([self._rows[p], np.zeros_like(self._rows[p])])
        self._rows[p][self._n[p]] = row
        self._n[p] += 1
        self._end[p] = row[T0] + row[TTURN] + row[TACT]
        self._end_pos[p] = row[X0:Y0 + 1] + row[LEN] * row[DX:DY + 1]
        self._end_psi[p] = row[PSI0] + row[DPSI]
        self._end_dist[p] = row[D0] + row[LEN]

    def _extend(self, p: int) -> None:
        rng = self._rngs[p]
        t0, xy0 = float(self._end[p]), self._end_pos[p].copy()
        psi0, dist0 = float(self._end_psi[p]), float(self._end_dist[p])
        v = float(self._speed[p] * rng.uniform(0.85, 1.1))
        u = rng.random()
        if self._sitter[p] and u < P_SIT:
            seat = self.scene.seats[int(rng.integers(len(self.scene.seats)))]
            d = seat.xy_m - xy0
            if np.linalg.norm(d) > 0.05 and self._path_free(xy0, seat.xy_m):
                walk = self._segment(WALK, t0, xy0, psi0, float(np.arctan2(d[1], d[0])), seat.xy_m, 0.0,
                                     dist0, v)
                t1 = walk[T0] + walk[TTURN] + walk[TACT]
                sit = self._segment(SIT, t1, seat.xy_m, walk[PSI0] + walk[DPSI], seat.yaw_rad, seat.xy_m,
                                    rng.uniform(*SIT_S), dist0 + walk[LEN], v)
                if self._clear_of_others(p, [walk, sit]):
                    self._append(p, walk)
                    self._append(p, sit)
                    return
        elif u >= P_SIT + P_STAND or not self._sitter[p] and u >= P_STAND:
            for _ in range(8):
                xy1 = self._sample_free(rng)
                d = xy1 - xy0
                L = float(np.linalg.norm(d))
                if not MIN_WALK_M <= L <= MAX_WALK_M or not self._path_free(xy0, xy1):
                    continue
                walk = self._segment(WALK, t0, xy0, psi0, float(np.arctan2(d[1], d[0])), xy1, 0.0, dist0, v)
                if self._clear_of_others(p, [walk]):
                    self._append(p, walk)
                    return
            # No walk was clear of the others: wait a moment.
            self._append(p, self._segment(STAND, t0, xy0, psi0, psi0, xy0, rng.uniform(*WAIT_S), dist0, v))
            return
        # Stand (by choice, or when the seat was taken), looking somewhere new.
        psi1 = psi0 + rng.uniform(-0.5 * np.pi, 0.5 * np.pi)
        self._append(p, self._segment(STAND, t0, xy0, psi0, psi1, xy0, rng.uniform(*STAND_S), dist0, v))
