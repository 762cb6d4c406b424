"""Stage 4: multi-person tracking with stable global ids.

Each track holds the 19 body joints with a per-joint constant-velocity Kalman filter (state
position + velocity, 6×6 covariance per joint) or, for comparison, the reference method's 3-frame
moving-average velocity. Persons are assigned to tracks by an optimal assignment on the mean joint
distance to the tracks' predictions, gated by a distance that grows with the time since the track
was last seen. Tracks are born tentative, published after `min_hits_to_publish` observations,
die after `death_s` unseen; duplicates (tracks closer than the merge distance) are merged.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from api.joints import BONE_MEAN_M, BONE_PAIRS, BONE_SIGMA_M, N_BODY
from server.fusion.sanity import MERGE_MEAN_DIST_M, mean_joint_distance
from server.fusion.skeleton import SkeletonEstimate
from server.fusion.smallmat import lu_inv3

# White-noise acceleration spectral density of a joint, m²/s³. Chosen by the error of 100 ms
# predictions (the feedback horizon) on synthetic walkers with swinging limbs (5 cameras, 4 persons,
# 2 px noise): q = 0.5/1/2/4/8/16 → 53.5/50.1/48.5/48.5/50.3/53.9 mm; the reference 3-frame moving
# average ("ma3") 54.3 mm. MPJPE of the filtered output: KF q = 4 9.3 mm, ma3 11.2 mm. On Shelf
# 300–450 PCP is 98.7 (KF) vs 98.6 (ma3). So the KF replaces the reference's moving average.
KF_ACCEL_PSD: Final = 4.0
# Velocity σ of a freshly seen joint (m/s): anything a walking person's joint does.
KF_INIT_VEL_SIGMA_MPS: Final = 1.0
# Reference parameters, "tracking": predicted covariance + 0.12² m² (moving-average model).
MA_PRED_VAR_M2: Final = 0.12**2
# Reference parameters, "tracking": a track dies after 1.0 s unseen.
DEATH_S: Final = 1.0
# Assignment gate on the mean joint distance: GATE_M + GATE_SIGMA_V_MPS · Δt (Δt since last seen).
GATE_M: Final = 0.35
GATE_SIGMA_V_MPS: Final = 1.5
# Confidence of an unmeasured joint decays by this factor per frameset.
UNMEASURED_CONF_DECAY: Final = 0.7
# Personal bone lengths: used once a bone was measured this often; σ = clip(sample std, floor, table σ).
PERSONAL_BONE_MIN_SAMPLES: Final = 10
PERSONAL_BONE_SIGMA_FLOOR_M: Final = 0.02

_FLOAT_MAX: Final = float(np.finfo(np.float64).max)

VelocityModel = Literal["kf", "ma3"]


@dataclass
class Track:
    """One tracked person. Arrays over the 19 body joints, world frame, metres, seconds."""

    track_id: int
    time_s: float
    x: NDArray[np.float64]  # (19, 3) position at time_s (NaN = never seen)
    v: NDArray[np.float64]  # (19, 3) velocity, m/s
    P: NDArray[np.float64]  # (19, 6, 6) covariance of [x, v] (KF) — for ma3 only P[:, :3, :3] is used
    conf: NDArray[np.float64]  # (19,) confidence in [0, 1]
    measured: NDArray[np.bool_]  # (19,) measured in the last update
    hits: int = 1
    first_seen_s: float = 0.0
    last_seen_s: float = 0.0
    history: deque[tuple[float, NDArray[np.float64]]] = field(default_factory=lambda: deque(maxlen=3))
    bone_n: NDArray[np.float64] = field(default_factory=lambda: np.zeros(len(BONE_PAIRS)))
    bone_mean: NDArray[np.float64] = field(default_factory=lambda: np.zeros(len(BONE_PAIRS)))
    bone_m2: NDArray[np.float64] = field(default_factory=lambda: np.zeros(len(BONE_PAIRS)))

    def bones(self, personal: bool) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(18,) bone means and σ for the skeleton graph: personal estimates where mature."""
        if not personal:
            return BONE_MEAN_M.copy(), BONE_SIGMA_M.copy()
        mature = self.bone_n >= PERSONAL_BONE_MIN_SAMPLES
        std = np.sqrt(self.bone_m2 / np.maximum(self.bone_n - 1, 1))
        sigma = np.clip(std, PERSONAL_BONE_SIGMA_FLOOR_M, BONE_SIGMA_M)
        return np.where(mature, self.bone_mean, BONE_MEAN_M), np.where(mature, sigma, BONE_SIGMA_M)

    def add_bone_samples(self, xyz_body: NDArray[np.float64]) -> None:
        """Welford update of the bone-length statistics from measured joints (19, 3)."""
        lengths = np.linalg.norm(xyz_body[BONE_PAIRS[:, 0]] - xyz_body[BONE_PAIRS[:, 1]], axis=-1)
        ok = np.isfinite(lengths)
        self.bone_n = self.bone_n + ok
        delta = np.where(ok, lengths - self.bone_mean, 0.0)
        self.bone_mean = self.bone_mean + delta / np.maximum(self.bone_n, 1)
        self.bone_m2 = self.bone_m2 + np.where(ok, delta * (lengths - self.bone_mean), 0.0)


def cv_transition(dt: float, accel_psd: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Constant-velocity F (6, 6) and process noise Q (6, 6) for state [x, v] over dt seconds."""
    F = np.eye(6)
    F[[0, 1, 2], [3, 4, 5]] = dt
    Q = np.zeros((6, 6))
    i = np.arange(3)
    Q[i, i] = accel_psd * dt**3 / 3
    Q[i, i + 3] = Q[i + 3, i] = accel_psd * dt**2 / 2
    Q[i + 3, i + 3] = accel_psd * dt
    return F, Q


def cv_transitions(dt: NDArray[np.float64], accel_psd: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`cv_transition` for n time steps dt (n,) at once -> F (n, 6, 6), Q (n, 6, 6)."""
    d = dt[:, None, None]
    i3 = np.eye(3)
    F = np.broadcast_to(np.eye(6), (dt.shape[0], 6, 6)).copy()
    F[:, :3, 3:] = d * i3
    Q = np.empty((dt.shape[0], 6, 6))
    Q[:, :3, :3] = accel_psd * d**3 / 3 * i3
    Q[:, :3, 3:] = Q[:, 3:, :3] = accel_psd * d**2 / 2 * i3
    Q[:, 3:, 3:] = accel_psd * d * i3
    return F, Q


class Tracker:
    """Tracks persons across framesets (sequential by nature; vectorised over joints)."""

    def __init__(
        self,
        velocity_model: VelocityModel = "kf",
        accel_psd: float = KF_ACCEL_PSD,
        death_s: float = DEATH_S,
        tentative_death_s: float = 0.2,
        min_hits_to_publish: int = 1,
        gate_m: float = GATE_M,
        gate_sigma_v_mps: float = GATE_SIGMA_V_MPS,
        merge_dist_m: float = MERGE_MEAN_DIST_M,
    ) -> None:
        self.velocity_model = velocity_model
        self.accel_psd = accel_psd
        self.death_s = death_s
        self.tentative_death_s = tentative_death_s
        self.min_hits_to_publish = min_hits_to_publish
        self.gate_m = gate_m
        self.gate_sigma_v_mps = gate_sigma_v_mps
        self.merge_dist_m = merge_dist_m
        self.tracks: list[Track] = []
        self._next_id = 0

    # ---- prediction ---------------------------------------------------------------------------
    def predict_tracks(
        self, tracks: list[Track], t: float | NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tracks predicted to time t (scalar, or (S,) times for S targets at once).

        Returns joints (T, 19, 3) and position covariance (T, 19, 3, 3), with a leading S axis when
        t is an array. KF: with F = [[I, Δt I], [0, I]] the position block of F P Fᵀ + Q is
        Pxx + Δt (Pxv + Pvx) + Δt² Pvv + q Δt³/3 I. Moving average: last covariance + 0.12² I.
        """
        lead = np.shape(t)
        if not tracks:
            return np.zeros((*lead, 0, N_BODY, 3)), np.zeros((*lead, 0, N_BODY, 3, 3))
        t_arr = np.asarray(t, dtype=np.float64)[..., None]
        times = np.array([tr.time_s for tr in tracks], dtype=np.float64)
        P = np.stack([tr.P for tr in tracks])
        if self.velocity_model == "kf":  # compiled, the expressions below per joint
            f64 = np.ascontiguousarray  # the kernel's signature: C-contiguous float64
            x, cov = kf_predict(f64(np.stack([tr.x for tr in tracks]), np.float64),
                                f64(np.stack([tr.v for tr in tracks]), np.float64), f64(P, np.float64), times,
                                f64(t_arr.reshape(-1)), float(self.accel_psd))
            return x.reshape(*lead, *x.shape[1:]), cov.reshape(*lead, *cov.shape[1:])
        dt = (t_arr - times)[..., None, None]  # (..., T, 1, 1)
        x = np.stack([tr.x for tr in tracks]) + dt * np.stack([tr.v for tr in tracks])
        dt4 = dt[..., None]
        if self.velocity_model == "kf":
            cov = (P[..., :3, :3] + dt4 * (P[..., :3, 3:] + P[..., 3:, :3]) + dt4**2 * P[..., 3:, 3:]
                   + self.accel_psd * np.abs(dt4) ** 3 / 3 * np.eye(3))
        else:
            cov = np.broadcast_to(P[..., :3, :3] + MA_PRED_VAR_M2 * np.eye(3), (*lead, *P.shape[:2], 3, 3))
        return x, cov

    @staticmethod
    def predict_positions(tracks: list[Track], t: float) -> NDArray[np.float64]:
        """Joints (T, 19, 3) of tracks at time t (both velocity models move joints at their
        velocity): the position half of `predict_tracks`, without stacking the covariances."""
        if not tracks:
            return np.zeros((0, N_BODY, 3))
        dt = (t - np.array([tr.time_s for tr in tracks]))[:, None, None]
        return np.stack([tr.x for tr in tracks]) + dt * np.stack([tr.v for tr in tracks])

    def predict_track(self, tr: Track, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One track at time t: joints (19, 3) and covariance (19, 3, 3)."""
        x, cov = self.predict_tracks([tr], t)
        return x[0], cov[0]

    def predict(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """All tracks at time t: (T, 19, 3), (T, 19, 3, 3)."""
        return self.predict_tracks(self.tracks, t)

    # ---- assignment -------------------------------------------------------------------------
    def assign(
        self, xyz_body: NDArray[np.float64], t: float, pred: NDArray[np.float64] | None = None
    ) -> NDArray[np.int64]:
        """Track index (into self.tracks) for each person (K, 19, 3) at time t, -1 = new person.

        pred: (T, 19, 3) the tracks already predicted to t (computed here when None).
        """
        K, T = xyz_body.shape[0], len(self.tracks)
        out = np.full(K, -1, dtype=np.int64)
        if K == 0 or T == 0:
            return out
        if pred is None:
            pred, _ = self.predict(t)
        D = mean_joint_distance(xyz_body, pred)
        gate = self.gate_m + self.gate_sigma_v_mps * np.array([t - tr.last_seen_s for tr in self.tracks])
        cost = D / gate[None, :]
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
        for r, c in zip(rows, cols, strict=True):
            if cost[r, c] < 1.0:
                out[r] = c
        return out

    # ---- update ------------------------------------------------------------------------------
    def update(
        self, t: float, assignment: NDArray[np.int64], skel: SkeletonEstimate,
        raw_xyz_body: NDArray[np.float64], conf_body: NDArray[np.float64],
    ) -> None:
        """Fold the refined skeletons (K persons) into their tracks, create new ones, expire and merge.

        assignment: (K,) from `assign`; raw_xyz_body: (K, 19, 3) triangulated joints (bone statistics);
        conf_body: (K, 19) 2D confidence of the triangulated joints.
        """
        ks = np.flatnonzero(assignment >= 0)
        if self.velocity_model == "kf" and ks.size:
            self._kf_update([self.tracks[int(assignment[k])] for k in ks], t, skel, ks)
        for k in ks:
            tr = self.tracks[int(assignment[k])]
            if self.velocity_model != "kf":
                self._ma_update(tr, t, skel, int(k))
            meas = skel.measured[k] & skel.valid[k]
            tr.conf = np.where(meas, conf_body[k], tr.conf * UNMEASURED_CONF_DECAY)
            tr.measured = meas
            tr.hits += 1
            tr.time_s = tr.last_seen_s = t
            tr.add_bone_samples(raw_xyz_body[k])
        for k in np.flatnonzero(assignment < 0):
            if not np.any(skel.valid[k]):
                continue
            tr = self._new_track(t, skel, int(k), conf_body[k])
            tr.add_bone_samples(raw_xyz_body[k])
            self.tracks.append(tr)
        self._expire(t)
        self._merge(t)

    def _new_track(self, t: float, skel: SkeletonEstimate, k: int, conf: NDArray[np.float64]) -> Track:
        P = np.zeros((N_BODY, 6, 6))
        P[:, :3, :3] = np.nan_to_num(skel.cov_m2[k])
        P[:, 3:, 3:] = KF_INIT_VEL_SIGMA_MPS**2 * np.eye(3)
        tr = Track(track_id=self._next_id, time_s=t, x=skel.xyz_m[k].copy(), v=np.zeros((N_BODY, 3)), P=P,
                   conf=np.where(skel.valid[k], conf, 0.0), measured=skel.measured[k].copy(),
                   first_seen_s=t, last_seen_s=t)
        tr.history.append((t, tr.x.copy()))
        self._next_id += 1
        return tr

    def _kf_update(
        self, tracks: list[Track], t: float, skel: SkeletonEstimate, ks: NDArray[np.int64]
    ) -> None:
        """Kalman predict + update of n tracks at once with skeleton rows ks (n,), per joint
        (compiled: `kf_step`)."""
        def c(a: NDArray[Any]) -> NDArray[np.float64]:  # the kernel's signature: C-contiguous float64
            return np.ascontiguousarray(a, dtype=np.float64)

        x, P = kf_step(c(np.stack([tr.x for tr in tracks])), c(np.stack([tr.v for tr in tracks])),
                       c(np.stack([tr.P for tr in tracks])), c(t - np.array([tr.time_s for tr in tracks])),
                       c(skel.xyz_m[ks]), c(skel.cov_m2[ks]), np.ascontiguousarray(skel.measured[ks] & skel.valid[ks]),
                       np.ascontiguousarray(skel.valid[ks]), float(self.accel_psd), KF_INIT_VEL_SIGMA_MPS**2)
        for i, tr in enumerate(tracks):
            tr.x, tr.v, tr.P = x[i, :, :3].copy(), x[i, :, 3:].copy(), P[i]

    def _ma_update(self, tr: Track, t: float, skel: SkeletonEstimate, k: int) -> None:
        """Reference model: position from the skeleton, velocity over the last 3 framesets."""
        z, R = skel.xyz_m[k], skel.cov_m2[k]
        est = skel.valid[k]
        x_new = np.where(est[:, None], z, tr.x + (t - tr.time_s) * tr.v)
        tr.history.append((t, x_new.copy()))
        t0, x0 = tr.history[0]
        if t - t0 > 1e-6:
            tr.v = np.nan_to_num((x_new - x0) / (t - t0))
        tr.x = x_new
        tr.P[:, :3, :3] = np.where(est[:, None, None], R, tr.P[:, :3, :3] + MA_PRED_VAR_M2 * np.eye(3))

    def _expire(self, t: float) -> None:
        self.tracks = [
            tr for tr in self.tracks
            if t - tr.last_seen_s <= (self.death_s if tr.hits >= self.min_hits_to_publish
                                      else self.tentative_death_s)
        ]

    def _merge(self, t: float) -> None:
        """Duplicates (mean joint distance below the merge gate) keep the track seen most often."""
        if len(self.tracks) < 2:
            return
        pred = self.predict_positions(self.tracks, t)
        D = mean_joint_distance(pred, pred)
        order = sorted(range(len(self.tracks)), key=lambda i: (-self.tracks[i].hits, self.tracks[i].track_id))
        dead: set[int] = set()
        for i in order:
            if i in dead:
                continue
            for j in range(len(self.tracks)):
                if j != i and j not in dead and D[i, j] < self.merge_dist_m:
                    dead.add(j)
        self.tracks = [tr for i, tr in enumerate(self.tracks) if i not in dead]

    def published(self, t: float, max_unseen_s: float) -> list[Track]:
        """Tracks to report at time t: confirmed, and seen within `max_unseen_s`."""
        return [tr for tr in self.tracks
                if tr.hits >= self.min_hits_to_publish and t - tr.last_seen_s <= max_unseen_s]


@numba.njit("Tuple((float64[:, :, ::1], float64[:, :, :, ::1]))(float64[:, :, ::1], float64[:, :, ::1], "
            "float64[:, :, :, ::1], float64[::1], float64[:, :, ::1], float64[:, :, :, ::1], boolean[:, ::1], "
            "boolean[:, ::1], float64, float64)", cache=True)
def kf_step(
    x_old: NDArray[np.float64], v_old: NDArray[np.float64], P_old: NDArray[np.float64], dt: NDArray[np.float64],
    z: NDArray[np.float64], R: NDArray[np.float64], meas: NDArray[np.bool_], est: NDArray[np.bool_],
    accel_psd: float, init_vel_var: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Constant-velocity Kalman predict + update of n tracks' 19 joints: state x_old, v_old (n, 19, 3),
    covariance P_old (n, 19, 6, 6) over dt (n,) s, skeleton z (n, 19, 3) / R (n, 19, 3, 3), measured
    and estimated joints (n, 19) -> state [x, v] (n, 19, 6) and P (n, 19, 6, 6).

    - measured: predict (F P Fᵀ + Q, `cv_transition`) and update with z, R (P symmetrised);
    - estimated but not measured: the skeleton's position (the prediction pulled by the bones) with
      its covariance; the prediction–skeleton correlation is unknown, so the cross terms go;
    - first estimate of a joint never seen: z, R, the mean velocity of the track's known joints.
    """
    n, J = x_old.shape[0], x_old.shape[1]
    x = np.empty((n, J, 6))
    P = np.empty((n, J, 6, 6))
    F = np.zeros((6, 6))
    Q = np.zeros((6, 6))
    FP = np.empty((6, 6))
    S = np.empty((3, 3))
    S_inv = np.empty((3, 3))
    Kg = np.empty((6, 3))
    Pu = np.empty((6, 6))
    state = np.empty(6)
    for i in range(n):
        d = dt[i]
        F[:] = 0.0
        Q[:] = 0.0
        for a in range(6):
            F[a, a] = 1.0
        for a in range(3):
            F[a, a + 3] = d
            Q[a, a] = accel_psd * d**3 / 3
            Q[a, a + 3] = Q[a + 3, a] = accel_psd * d**2 / 2
            Q[a + 3, a + 3] = accel_psd * d
        v_sum = np.zeros(3)
        n_known = 0
        for j in range(J):
            for a in range(3):
                state[a], state[a + 3] = x_old[i, j, a], v_old[i, j, a]
            for a in range(6):
                acc = 0.0
                for k in range(6):
                    acc += F[a, k] * state[k]
                x[i, j, a] = acc
            for a in range(6):
                for b in range(6):
                    acc = 0.0
                    for k in range(6):
                        acc += F[a, k] * P_old[i, j, k, b]
                    FP[a, b] = acc
            for a in range(6):
                for b in range(6):
                    acc = 0.0
                    for k in range(6):
                        acc += FP[a, k] * F[b, k]
                    P[i, j, a, b] = acc + Q[a, b]
            known = np.isfinite(x_old[i, j, 0])
            if est[i, j] and known:
                if meas[i, j]:
                    for a in range(3):
                        for b in range(3):
                            S[a, b] = P[i, j, a, b] + R[i, j, a, b]
                    lu_inv3(S, S_inv)
                    for a in range(6):
                        for b in range(3):
                            acc = 0.0
                            for k in range(3):
                                acc += P[i, j, a, k] * S_inv[k, b]
                            Kg[a, b] = acc
                    innov = np.empty(3)
                    for a in range(3):
                        innov[a] = z[i, j, a] - x[i, j, a]
                    for a in range(6):
                        acc = 0.0
                        for k in range(3):
                            acc += Kg[a, k] * innov[k]
                        x[i, j, a] += acc
                    for a in range(6):
                        for b in range(6):
                            acc = 0.0
                            for k in range(3):
                                acc += Kg[a, k] * P[i, j, k, b]
                            Pu[a, b] = P[i, j, a, b] - acc
                    for a in range(6):
                        for b in range(6):
                            P[i, j, a, b] = 0.5 * (Pu[a, b] + Pu[b, a])
                else:
                    for a in range(3):
                        x[i, j, a] = z[i, j, a]
                        for b in range(3):
                            P[i, j, a, b] = R[i, j, a, b]
                            P[i, j, a, b + 3] = 0.0
                            P[i, j, a + 3, b] = 0.0
            if known:
                n_known += 1
                for a in range(3):
                    vv = x[i, j, a + 3]  # as np.nan_to_num
                    v_sum[a] += 0.0 if np.isnan(vv) else min(max(vv, -_FLOAT_MAX), _FLOAT_MAX)
        for j in range(J):
            if est[i, j] and not np.isfinite(x_old[i, j, 0]):  # fresh
                for a in range(3):
                    x[i, j, a] = z[i, j, a]
                    x[i, j, a + 3] = v_sum[a] / max(n_known, 1)
                for a in range(6):
                    for b in range(6):
                        P[i, j, a, b] = 0.0
                for a in range(3):
                    for b in range(3):
                        P[i, j, a, b] = R[i, j, a, b]
                    P[i, j, a + 3, a + 3] = init_vel_var
    return x, P


@numba.njit("Tuple((float64[:, :, :, ::1], float64[:, :, :, :, ::1]))(float64[:, :, ::1], float64[:, :, ::1], "
            "float64[:, :, :, ::1], float64[::1], float64[::1], float64)", cache=True)
def kf_predict(
    x: NDArray[np.float64], v: NDArray[np.float64], P: NDArray[np.float64], time_s: NDArray[np.float64],
    t_s: NDArray[np.float64], accel_psd: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """T tracks' joints x, v (T, 19, 3) and covariance P (T, 19, 6, 6) at time_s (T,), predicted to each
    of M times t_s (M,) -> joints (M, T, 19, 3) and position covariance (M, T, 19, 3, 3):
    x + Δt v and Pxx + Δt (Pxv + Pvx) + Δt² Pvv + q |Δt|³/3 I (`Tracker.predict_tracks`)."""
    T, J = x.shape[0], x.shape[1]
    M = t_s.shape[0]
    xo = np.empty((M, T, J, 3))
    co = np.empty((M, T, J, 3, 3))
    for m in range(M):
        for i in range(T):
            dt = t_s[m] - time_s[i]
            q = accel_psd * abs(dt) ** 3.0 / 3
            for j in range(J):
                for a in range(3):
                    xo[m, i, j, a] = x[i, j, a] + dt * v[i, j, a]
                    for b in range(3):
                        co[m, i, j, a, b] = (P[i, j, a, b] + dt * (P[i, j, a, b + 3] + P[i, j, a + 3, b])
                                             + dt**2 * P[i, j, a + 3, b + 3] + q * (1.0 if a == b else 0.0))
    return xo, co
