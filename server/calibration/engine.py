"""The calibration pipeline composed: framesets in, refined camera poses out (synchronous, pure).

    engine = CalibrationEngine(cameras, T_initial, settings, reference_camera="cam_0")
    for frameset in framesets:
        engine.add_frameset(frameset)   # filter → associate → queue; a cycle every 0.5 s of capture time
    engine.T_world_camera               # (C, 4, 4) current estimate, engine.camera_ids order
    engine.finish()                     # the run ends: the bundle adjustment over the archive

Two estimators share the state. The online one (a GTSAM graph over 50 queued hypotheses every 0.5 s,
fused by the per-camera SE(3) filter) follows the people live; the bundle adjustment (bundle.py) solves
one graph over the archive — a few of every cycle's filtered framesets, associated afresh under the
estimate of the solve — first after `bundle_every_s`, then every `bundle_next_s` (of watched time:
watched_step_s) over the whole archive, and at the end, and restarts the filters from its result
(its marginals scaled by the solve's variance of unit weight). The end solve is the run's result
(CalibrationRun calls finish() when the run finishes, converges or is stopped). Before every solve but
the first, a camera whose guess is too far off for association to reach it is placed by resection
(resect.py) against the persons the cameras the previous solve solved see; after the end solve, once
more against the cameras it solved itself, and the end solve runs again if one moved.

Convergence (`converged_at_s`) is decided on the periodic solves, not on the online estimate: each
solve moves the cameras in a step, so the online estimate never stays still for long, while two
solves over the growing archive that agree say the data have stopped changing the answer
(solves_agree).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from server.calibration.associate import associate
from server.calibration.bundle import BUNDLE_MIN_CONFIDENCE, bundle_adjust
from server.calibration.checks import SolveSupport, components, unconstrained_cameras
from server.calibration.config import CalibrationSettings
from server.calibration.coverage import GRID_COLS, GRID_ROWS, cell_counts, covered_share
from server.calibration.filter import CalibrationDetections, filter_frameset
from server.calibration.hypotheses import (
    Hypothesis,
    HypothesisQueue,
    biased_permutation,
    make_hypotheses,
    select_spaced,
)
from server.calibration.lie import angle_deg, invert, se3_log
from server.calibration.optimise import solve_cycle
from server.calibration.refine import (
    PROCESS_SIGMA_DEG,
    PROCESS_SIGMA_M,
    ceiling_factor,
    consistency_inflation,
    information_update,
    match_initial_scale,
    pose_covariance,
)
from server.calibration.resect import resect_rig
from server.fusion.types import Frameset

# A gap between two consecutive framesets counts towards a periodic solve up to this much capture
# time (s): a live child's usual gaps (an online cycle, 0.4-0.7 s idle, more when loaded) count
# whole; a solve of tens of seconds, or a pause in the stream, counts only this much.
MAX_FRAMESET_GAP_S = 2.0


@dataclass(frozen=True)
class CycleStats:
    """One optimisation cycle: capture time (s), wall seconds, hypotheses and landmarks in the
    graph, mean reprojection error before/after (px), the largest camera update (m, deg) and the
    Umeyama scale applied."""

    index: int
    time_s: float
    wall_s: float
    hypotheses: int
    landmarks: int
    reproj_px_before: float
    reproj_px_after: float
    max_step_m: float
    max_step_deg: float
    scale: float


@dataclass(frozen=True)
class BundleStats:
    """One bundle adjustment: capture time (s), wall seconds, hypotheses solved, views dropped as
    outliers, mean reprojection error before/after (px), the largest camera update (m, deg)."""

    time_s: float
    wall_s: float
    hypotheses: int
    views_dropped: int
    reproj_px_before: float
    reproj_px_after: float
    max_step_m: float
    max_step_deg: float
    final: bool
    # The solve's actual / claimed keypoint σ (√ optimise.variance_factor).
    sigma0: float = float("nan")
    # Cameras it solved (the reference included), and for a periodic solve after the first the largest
    # camera step from the previous periodic solve's result (m, deg): the convergence test's inputs.
    solved: int = 0
    since_previous_m: float = float("nan")
    since_previous_deg: float = float("nan")
    # Resections (resect.py) just before this solve and, for the end solve, against its own first result
    # (solved again after them; a camera placed both times counts twice), and the wall seconds of the
    # association and resection (not in wall_s; the first round reuses that association when no camera
    # moved). Only the last record of a bundle() call carries them.
    resected: int = 0
    resect_wall_s: float = 0.0


@dataclass(frozen=True)
class ResectionStats:
    """One camera moved by resection before a solve at capture time time_s: the archived detections
    its old and its new pose explain, and how far it moved (m, deg)."""

    time_s: float
    camera_id: str
    inliers_before: int
    inliers_after: int
    moved_m: float
    moved_deg: float


def watched_step_s(dt_s: float) -> float:
    """How much of the capture time between two consecutive framesets (dt_s) counts towards the next
    periodic solve: all of it up to MAX_FRAMESET_GAP_S, no more.

    A live run's child takes no framesets while it solves (the parent keeps only the newest), and a
    solve over the whole archive takes tens of seconds: counted in capture time, the next solve would
    be due at once, over the same data, and two solves over the same data agree by construction — the
    convergence test would pass on no new evidence. Counted in watched time, a periodic solve follows
    at least `bundle_next_s` − MAX_FRAMESET_GAP_S of new framesets, live as in the benchmark's replay
    (no gaps there)."""
    return min(max(dt_s, 0.0), MAX_FRAMESET_GAP_S)


def largest_step(T_from: NDArray[np.float64], T_to: NDArray[np.float64]) -> tuple[float, float]:
    """The largest camera motion from the rig T_from to T_to (C, 4, 4): (m of the centres, deg)."""
    d = invert(T_from) @ T_to
    return float(np.max(np.linalg.norm(d[:, :3, 3], axis=-1))), float(np.max(angle_deg(d[:, :3, :3])))


def solves_agree(
    T_previous: NDArray[np.float64], T_current: NDArray[np.float64], solved: NDArray[np.bool_],
    sigma_m: NDArray[np.float64], sigma_deg: NDArray[np.float64], ref_index: int, settings: CalibrationSettings,
) -> bool:
    """The convergence test: two consecutive periodic bundle solves, T_previous and T_current (C, 4, 4),
    agree — every camera moved less than converged_m / converged_deg between them — every camera was
    solved by both (solved (C,)) and the current one's σ (sigma_m, sigma_deg (C,), largest axis) is under
    converged_sigma_m / converged_sigma_deg (the reference, the gauge, exempt).

    `solved` is what keeps a camera nobody has walked past from passing: it does not move between the
    solves either (a movement test alone fired at 36.9 s at 0.14 m true error that way). The σ bound
    keeps two solves that agree by chance while the data still leave a camera loose from passing."""
    s = settings
    others = np.arange(T_current.shape[0]) != ref_index
    if not np.all(solved[others]):
        return False
    if np.max(sigma_m[others]) > s.converged_sigma_m or np.max(sigma_deg[others]) > s.converged_sigma_deg:
        return False
    step_m, step_deg = largest_step(T_previous, T_current)
    return step_m < s.converged_m and step_deg < s.converged_deg


class CalibrationEngine:
    """The state of one calibration: the queue, the per-camera filters and the run's statistics."""

    def __init__(
        self, cameras: Mapping[str, CameraModel], T_initial: Mapping[str, NDArray[np.float64]],
        settings: CalibrationSettings | None = None, reference_camera: str | None = None,
    ) -> None:
        self.settings = settings or CalibrationSettings()
        self.camera_ids: tuple[str, ...] = tuple(sorted(cameras))
        if len(self.camera_ids) < 2:
            raise ValueError(f"calibration needs at least 2 cameras with intrinsics, got {len(self.camera_ids)}")
        missing = [c for c in self.camera_ids if c not in T_initial]
        if missing:
            raise ValueError(f"no initial pose for {missing}")
        # Without a choice, the reference is picked at the first cycle: the camera in most hypotheses
        # (a reference that sees nobody would leave the whole graph floating on its priors).
        self._auto_reference = reference_camera is None
        ref = reference_camera or self.camera_ids[0]
        if ref not in cameras:
            raise ValueError(f"reference camera {ref!r} is not one of {list(self.camera_ids)}")
        self.reference_camera = ref
        self.ref_index = self.camera_ids.index(ref)
        self.index = {sid: i for i, sid in enumerate(self.camera_ids)}
        self.cameras = {sid: cameras[sid] for sid in self.camera_ids}
        self.focal_px = np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in self.cameras.values()])
        self.T_initial = np.stack([np.asarray(T_initial[s], dtype=np.float64) for s in self.camera_ids])
        self.T_world_camera = self.T_initial.copy()
        C = len(self.camera_ids)
        P0 = pose_covariance(self.settings.initial_sigma_m, self.settings.initial_sigma_deg)
        self.P = np.broadcast_to(P0, (C, 6, 6)).copy()
        self.P[self.ref_index] = pose_covariance(1e-6, 1e-6)
        self.Q = pose_covariance(PROCESS_SIGMA_M, PROCESS_SIGMA_DEG)
        self.queue = HypothesisQueue(self.settings.queue_len)
        self.archive = HypothesisQueue(self.settings.archive_len)  # the bundle adjustment's sample
        self._arrived: list[Hypothesis] = []  # hypotheses since the previous cycle
        # The final bundle's frames: a few filtered framesets per cycle, re-associated at the end
        # under the estimate of then (not the guess of the time they arrived).
        self.frame_archive: deque[CalibrationDetections] = deque(maxlen=self.settings.archive_frames_len)
        self._frame_keys: deque[bytes] = deque()  # frame_archive's content keys, same order
        self._archived_keys: set[bytes] = set()
        self._arrived_frames: list[CalibrationDetections] = []
        self._frame_rng = np.random.default_rng([self.settings.seed, 1])  # leaves self.rng's draws as they were
        self.bundles: list[BundleStats] = []
        self.resections: list[ResectionStats] = []
        self._resect_rng = np.random.default_rng([self.settings.seed, 2])  # leaves self.rng's draws as they were
        self._last_bundle_s: float | None = None
        # Capture time during which framesets came (watched_step_s), and its value at the last solve:
        # the periodic solves' clock.
        self.watched_s = 0.0
        self._last_bundle_watched_s = 0.0
        # The previous periodic solve's poses (C, 4, 4) and the cameras it solved (C,): the convergence test.
        self._last_solve: tuple[NDArray[np.float64], NDArray[np.bool_]] | None = None  # periodic
        self._last_solved = np.zeros(len(self.camera_ids), dtype=bool)  # by any solve, the end solve too
        self._last_support: SolveSupport | None = None  # what that solve rested on: decides unconstrained()
        self.rng = np.random.default_rng(self.settings.seed)
        self.cycles: list[CycleStats] = []
        self.framesets_seen = 0
        self.framesets_used = 0
        self.hypotheses_used = 0
        self.inflations = 0  # camera-cycles whose covariance was inflated (refine.consistency_inflation)
        self.mixed_total = 0  # hypotheses whose views carry different track ids (see Hypothesis.mixed)
        self.detections = np.zeros(C, dtype=np.int64)
        self.observations = np.zeros(C, dtype=np.int64)
        self.co_observed = np.zeros((C, C), dtype=bool)
        # Keypoints of the run's person hypotheses (those the solves take) per camera and image cell.
        self.image_cell_keypoints = np.zeros((C, GRID_ROWS * GRID_COLS), dtype=np.int64)
        self.start_time_s: float | None = None
        self.last_time_s: float | None = None
        self._last_cycle_s: float | None = None
        self.converged_at_s: float | None = None

    # feeding -----------------------------------------------------------------------------------
    def add_frameset(self, frameset: Frameset) -> CycleStats | None:
        """Take one frameset; returns the stats of the cycle it triggered, if any."""
        self.framesets_seen += 1
        t = frameset.capture_time_s
        if self.start_time_s is None:
            self.start_time_s = t
        if self.last_time_s is not None:
            self.watched_s += watched_step_s(t - self.last_time_s)
        self.last_time_s = t
        det = filter_frameset(frameset, self.cameras, self.index, self.settings)
        if det is not None:
            self.framesets_used += 1
            self.detections += np.bincount(det.camera, minlength=len(self.camera_ids))
            groups = associate(det, self.T_world_camera, self.settings)
            hyps = make_hypotheses(det, groups, self.T_world_camera)
            self.mixed_total += sum(h.mixed for h in hyps)
            self.queue.extend(hyps)
            self._arrived.extend(hyps)
            if hyps:
                self._arrived_frames.append(det)
                self.image_cell_keypoints += cell_counts(
                    np.concatenate([h.camera for h in hyps]), np.concatenate([h.xn for h in hyps]),
                    np.concatenate([h.conf for h in hyps]), list(self.cameras.values()), BUNDLE_MIN_CONFIDENCE)
        due = self._last_cycle_s is None or t - self._last_cycle_s >= self.settings.cycle_period_s
        if due and len(self.queue) >= self.settings.min_queued:
            self._last_cycle_s = t
            stats = self.cycle(t)
            s = self.settings
            first = self._last_bundle_s is None or s.bundle_next_s is None
            every = s.bundle_every_s if first else s.bundle_next_s
            if every is not None and self.watched_s - self._last_bundle_watched_s >= every:
                self.bundle(t)
            return stats
        return None

    # optimisation ------------------------------------------------------------------------------
    def cycle(self, time_s: float) -> CycleStats:
        s = self.settings
        t0 = time.perf_counter()
        items = self.queue.items()
        if self._auto_reference and not self.cycles:
            counts = np.bincount(np.concatenate([h.camera for h in items]), minlength=len(self.camera_ids))
            self._set_reference(int(np.argmax(counts)))
        centres = np.stack([h.centre_world_m for h in items])
        order = biased_permutation(len(items), s.newer_bias, self.rng)
        hyps = [items[i] for i in select_spaced(centres, order, s.hypotheses_per_cycle, s.min_spacing_m)]
        P_prior = self.P + self.Q
        P_prior[self.ref_index] = self.P[self.ref_index]
        res = solve_cycle(hyps, self.T_world_camera, P_prior, self.ref_index, self.focal_px, s.robust_k,
                          s.max_iterations)
        # Only cameras tied to the reference this cycle: a group that shares no person with it has a
        # free gauge, and its drift along it must not be taken for a measurement.
        label = components(res.co_observed | np.eye(len(self.camera_ids), dtype=bool))
        upd = (res.n_obs > 0) & (label == label[self.ref_index])
        upd[self.ref_index] = False
        T_new, P_new = self.T_world_camera.copy(), P_prior.copy()
        P_new[self.ref_index] = self.P[self.ref_index]
        if np.any(upd):
            nu_post = se3_log(invert(self.T_world_camera[upd]) @ res.T_world_camera[upd])
            T_new[upd], P_new[upd], _ = information_update(self.T_world_camera[upd], P_prior[upd], nu_post,
                                                           res.cov[upd])
            if s.inflation_max > 1.0:
                alpha = consistency_inflation(P_prior[upd], nu_post, res.cov[upd], s.inflation_max)
                # Inflated without bound, a camera fed mixed hypotheses ran away (4.5 m in 3 of 6 seeds).
                alpha = np.clip(alpha, 1.0, np.maximum(1.0, ceiling_factor(
                    P_new[upd], s.inflation_ceiling_m, s.inflation_ceiling_deg)))
                P_new[upd] *= alpha[:, None, None]
                self.inflations += int(np.sum(alpha > 1.0))
        T_new, scale = match_initial_scale(T_new, self.T_initial, self.ref_index)
        step_m, step_deg = largest_step(self.T_world_camera, T_new)
        self.T_world_camera, self.P = T_new, P_new
        self.hypotheses_used += len(hyps)
        self.observations += res.n_obs
        self.co_observed |= res.co_observed
        stats = CycleStats(
            index=len(self.cycles), time_s=time_s, wall_s=time.perf_counter() - t0, hypotheses=len(hyps),
            landmarks=res.n_landmarks, reproj_px_before=res.reproj_px_before,
            reproj_px_after=res.reproj_px_after, max_step_m=step_m, max_step_deg=step_deg, scale=scale,
        )
        self.cycles.append(stats)
        self._archive_arrived(self._arrived)
        return stats

    def _archive_arrived(self, arrived: list[Hypothesis]) -> None:
        """Keep a well-spread few of the hypotheses that arrived since the previous cycle."""
        if arrived:
            centres = np.stack([h.centre_world_m for h in arrived])
            order = self.rng.permutation(len(arrived)).astype(np.int64)
            keep = select_spaced(centres, order, self.settings.archive_per_cycle, self.settings.min_spacing_m)
            self.archive.extend([arrived[i] for i in keep])
        self._arrived = []
        # Each distinct frameset once: one whose detections repeat an archived one's (a replay, a
        # sensor resending a frame) would count twice in every solve.
        fresh: dict[bytes, CalibrationDetections] = {}
        for det in self._arrived_frames:
            key = det.content_key()
            if key not in self._archived_keys:
                fresh.setdefault(key, det)
        keys, frames = list(fresh), list(fresh.values())
        if frames:
            pick = self._frame_rng.permutation(len(frames))[: self.settings.archive_frames_per_cycle]
            for i in np.sort(pick).tolist():
                self._archive_frame(keys[i], frames[i])
        self._arrived_frames = []

    def _archive_frame(self, key: bytes, det: CalibrationDetections) -> None:
        """Append det (its content key) to the frame archive, evicting the oldest frame and its key together
        when it is full (an archive of length 0 keeps nothing)."""
        if not self.frame_archive.maxlen:
            return
        if len(self.frame_archive) == self.frame_archive.maxlen:
            self.frame_archive.popleft()
            self._archived_keys.discard(self._frame_keys.popleft())
        self.frame_archive.append(det)
        self._frame_keys.append(key)
        self._archived_keys.add(key)

    def reassociated(
        self, T_world_camera: NDArray[np.float64] | None = None, *, final: bool = False,
    ) -> list[Hypothesis]:
        """The archived frames' hypotheses, associated afresh under T_world_camera (C, 4, 4; default:
        the current estimate); for the end solve (`final`) with the height range of
        settings.for_reassociation()."""
        return self.reassociated_frames(T_world_camera, final=final)[0]

    def reassociated_frames(
        self, T_world_camera: NDArray[np.float64] | None = None, *, final: bool = False,
    ) -> tuple[list[Hypothesis], NDArray[np.int64]]:
        """reassociated(), with the index into frame_archive of each hypothesis' frame (H,)."""
        T = self.T_world_camera if T_world_camera is None else T_world_camera
        out: list[Hypothesis] = []
        frame: list[int] = []
        settings = self.settings.for_reassociation() if final else self.settings
        for f, det in enumerate(self.frame_archive):
            found = make_hypotheses(det, associate(det, T, settings), T)
            out.extend(found)
            frame.extend([f] * len(found))
        return out, np.asarray(frame, dtype=np.int64)

    # bundle adjustment -------------------------------------------------------------------------
    def bundle(self, time_s: float, final: bool = False) -> BundleStats | None:
        """Solve one graph over the run's hypotheses (bundle.py) and restart the filters from its
        result: the poses and their marginal covariances (cameras tied to the reference only).

        With archived frames (the default), the hypotheses are those frames re-associated under the
        current estimate before each solve (`bundle_rounds` at the end; a well-spread `bundle_hypotheses` of
        them during the run, the newest `final_bundle_hypotheses` at the end): hypotheses associated
        under the early, poorer estimate (another person's torso within the gate, a view missed)
        would otherwise stay in the result. Shelf, frames 300–450 (no ground truth used): one solve
        over the sampled hypotheses ended 0.054 m / 1.12° from the official calibration, two
        re-associated ones 0.028 m / 0.76° (training median reprojection 2.90 → 2.80 px, official
        2.91). The solves during the run take one round (at 0.25 m / 10°, seed 0, a second 60 s
        round went from 0.064 to 0.117 m). A gate that kept a solve only if it explained the
        archived frames better (truncated reprojection of a fresh association) was tried and
        dropped: it refused the end solve that took seed 0 from 0.057 to 0.010 m. After the end solve's
        rounds, every camera but the reference is resected once against the cameras it solved, and the
        rounds run again if one moved (their stats then carry those resections)."""
        s = self.settings
        self._last_bundle_s = time_s
        self._last_bundle_watched_s = self.watched_s
        if not self.cycles:
            return None
        if not self.frame_archive:  # the sampled hypotheses, associated when they arrived
            items = self.archive.items()
            if len(items) < s.min_queued:
                return None
            hyps = items[-s.final_bundle_hypotheses:] if final else self._spaced(items, s.bundle_hypotheses)
            return self._commit(time_s, *self._solve_bundle(time_s, hyps, self.T_world_camera, final))
        rounds = s.bundle_rounds if final else 1
        # Every periodic solve after the first takes the whole archive, as the end solve does: those over
        # a spaced 600 stepped 0.10-0.34 m between solves 20 s apart to the end (their sample's noise,
        # seed 0), so two of them never agreed, while the end solve over all ended 0.011-0.019 m off.
        whole = final or (s.bundle_next_whole and self._last_solve is not None)
        t_resect = time.perf_counter()
        associated: list[Hypothesis] | None = None  # the first round's, when resection leaves the poses
        resected: list[ResectionStats] = []
        if s.resect and self._last_solve is not None:
            associated, frame_of = self.reassociated_frames(final=final)
            resected = self.resect_cameras(time_s, associated, frame_of, self._last_solve[1])
            if resected:
                associated = None
        resect_wall_s = time.perf_counter() - t_resect
        stats = self._solve_rounds(time_s, rounds, whole, final, associated)
        if final and s.resect and stats is not None:
            # The end solve's own result as the trusted rig: a run that ends before its first periodic
            # solve has had no resection at all, and a camera the solve left in a wrong basin is placed
            # again against the others (Shelf, seed 9: no periodic solve in its 60 s, cameras 3 and 4
            # 0.5 m / 5-7° off, 25.7 px held-out; camera 3 resected, solved again: 3.96 px).
            t_again = time.perf_counter()
            T_kept, P_kept, support_kept = self.T_world_camera.copy(), self.P.copy(), self._last_support
            items, frame_of = self.reassociated_frames(final=final)
            again = self.resect_cameras(time_s, items, frame_of, self._last_solved)
            resect_wall_s += time.perf_counter() - t_again
            if again:
                redone = self._solve_rounds(time_s, rounds, whole, final, None)
                if redone is None:  # too few hypotheses under the moved poses: the end solve's result stands
                    self.T_world_camera, self.P, self._last_support = T_kept, P_kept, support_kept
                    del self.resections[-len(again):]
                else:
                    resected += again
                    stats = redone
        if stats is not None and (resected or resect_wall_s > 1e-3):
            stats = replace(stats, resected=len(resected), resect_wall_s=resect_wall_s)
            self.bundles[-1] = stats
        return stats

    def _solve_rounds(
        self, time_s: float, rounds: int, whole: bool, final: bool, associated: list[Hypothesis] | None,
    ) -> BundleStats | None:
        """`rounds` solves, each over the archived frames associated afresh under the current estimate
        (the first over `associated` when given): over the newest `final_bundle_hypotheses` of their
        hypotheses (`whole`) or a spaced `bundle_hypotheses`; the last one's stats (None when too few
        hypotheses)."""
        s = self.settings
        stats = None
        for r in range(rounds):
            items = associated if r == 0 and associated is not None else self.reassociated(final=final)
            hyps = items[-s.final_bundle_hypotheses:] if whole else self._spaced(items, s.bundle_hypotheses)
            if len(hyps) < s.min_queued:
                break
            stats = self._commit(time_s, *self._solve_bundle(time_s, hyps, self.T_world_camera, final))
        return stats

    def resect_cameras(
        self, time_s: float, hyps: list[Hypothesis], frame_of: NDArray[np.int64], solved: NDArray[np.bool_],
    ) -> list[ResectionStats]:
        """Resection (resect.resect_rig) of every camera but the reference against the archived frames'
        persons (hyps, associated under the current estimate, frame_of (H,) their frames), triangulated by
        the cameras a solve solved (solved (C,): the previous periodic one's, or the end solve's own); a
        camera moved so restarts its filter from the initial σ."""
        s = self.settings
        if not hyps:
            return []
        trusted = solved.copy()
        trusted[self.ref_index] = True
        found = resect_rig(list(self.frame_archive), hyps, frame_of, self.T_world_camera, self.T_initial, trusted,
                           self.ref_index, self.focal_px, s, self._resect_rng)
        out = []
        T_new = self.T_world_camera.copy()
        for c, before, res in found:
            step_m, step_deg = largest_step(T_new[c:c + 1], res.T_world_camera[None])
            out.append(ResectionStats(time_s, self.camera_ids[c], before, res.inliers, step_m, step_deg))
            T_new[c] = res.T_world_camera
            self.P[c] = pose_covariance(s.initial_sigma_m, s.initial_sigma_deg)
        self.T_world_camera = T_new
        if out and self._last_support is not None:  # not solved jointly at its new pose until a solve commits
            since = self._last_support.resected_since
            since = np.zeros(len(self.camera_ids), dtype=bool) if since is None else since.copy()
            since[[self.index[r.camera_id] for r in out]] = True
            self._last_support = replace(self._last_support, resected_since=since)
        self.resections.extend(out)
        return out

    def _spaced(self, items: list[Hypothesis], n: int) -> list[Hypothesis]:
        if not items:
            return []
        centres = np.stack([h.centre_world_m for h in items])
        order = self.rng.permutation(len(items)).astype(np.int64)
        return [items[i] for i in select_spaced(centres, order, n, self.settings.min_spacing_m)]

    def _commit(self, time_s: float, T: NDArray[np.float64], P: NDArray[np.float64], stats: BundleStats,
                solved: NDArray[np.bool_], support: SolveSupport) -> BundleStats:
        """Take a solve's result; a periodic one is also the convergence test's next sample."""
        self.T_world_camera, self.P = T, P
        self._last_solved = solved.copy()
        self._last_support = support
        stats = replace(stats, solved=int(solved.sum()))
        previous = self._last_solve
        if not stats.final:
            self._last_solve = (T.copy(), solved)
            if previous is not None:
                step_m, step_deg = largest_step(previous[0], T)
                stats = replace(stats, since_previous_m=step_m, since_previous_deg=step_deg)
        self.bundles.append(stats)
        if not stats.final and previous is not None and self.converged_at_s is None:
            sig_m, sig_deg = self.sigma()
            if solves_agree(previous[0], T, previous[1] & solved, sig_m, sig_deg, self.ref_index, self.settings):
                start_s = self.start_time_s if self.start_time_s is not None else time_s
                self.converged_at_s = time_s - start_s
        return stats

    def _solve_bundle(
        self, time_s: float, hyps: list[Hypothesis], T_start: NDArray[np.float64], final: bool,
        P_start: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], BundleStats, NDArray[np.bool_], SolveSupport]:
        """One bundle solve from T_start: the new poses, covariances (P_start's where not updated), its
        stats, the cameras it solved (C,; the reference counts as solved) and what it rested on;
        nothing committed."""
        s = self.settings
        t0 = time.perf_counter()
        bundle = bundle_adjust(hyps, T_start, self.ref_index, self.focal_px, s.robust_k)
        res = bundle.solve
        label = components(res.co_observed | np.eye(len(self.camera_ids), dtype=bool))
        # A camera few hypotheses see is free to slide along its weak directions (the first solve, at
        # 30 s, put one 1.3 m off with a 3 px fit): it keeps the filter's estimate.
        upd = (res.n_obs >= s.bundle_min_factors) & (label == label[self.ref_index])
        upd[self.ref_index] = False
        T_new = T_start.copy()
        T_new[upd] = res.T_world_camera[upd]
        P_new = (self.P if P_start is None else P_start).copy()
        if res.marginals_ok:  # else the filters keep their covariance
            # Scaled by the solve's variance of unit weight: the keypoint covariances the detector
            # claims are not the residuals' (the simulated lab's ≈ 2.7× too wide in σ), and with
            # them the marginals never fell under the convergence bounds.
            vf = res.variance_factor if s.honest_covariance and np.isfinite(res.variance_factor) else 1.0
            P_new[upd] = vf * res.cov[upd]
        T_new, _ = match_initial_scale(T_new, self.T_initial, self.ref_index)
        step_m, step_deg = largest_step(self.T_world_camera, T_new)
        stats = BundleStats(
            time_s=time_s, wall_s=time.perf_counter() - t0, hypotheses=bundle.hypotheses,
            views_dropped=bundle.views_dropped, reproj_px_before=bundle.reproj_px_before,
            reproj_px_after=res.reproj_px_after,
            max_step_m=step_m, max_step_deg=step_deg, final=final,
            sigma0=float(np.sqrt(res.variance_factor)),
        )
        # Solved: a pose and an honest σ from this solve (without marginals, the filters' σ stands, and
        # the queue's reuse of hypotheses makes that one overconfident).
        solved = upd & res.marginals_ok
        solved[self.ref_index] = True
        support = SolveSupport(upd.copy(), res.n_obs.copy(), res.co_observed.copy(), s.bundle_min_factors)
        return T_new, P_new, stats, solved, support

    def finish(self) -> BundleStats | None:
        """The run ends: the final bundle adjustment (settings.bundle_at_end), once."""
        if not self.settings.bundle_at_end or any(b.final for b in self.bundles):
            return None
        return self.bundle(self.last_time_s if self.last_time_s is not None else 0.0, final=True)

    def _set_reference(self, index: int) -> None:
        P0 = pose_covariance(self.settings.initial_sigma_m, self.settings.initial_sigma_deg)
        self.P[self.ref_index] = P0
        self.ref_index = index
        self.reference_camera = self.camera_ids[index]
        self.P[index] = pose_covariance(1e-6, 1e-6)

    # results -----------------------------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        if self.start_time_s is None or self.last_time_s is None:
            return 0.0
        return self.last_time_s - self.start_time_s

    def sigma(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per-camera σ (C,) of position (m, largest axis) and orientation (deg, largest axis)."""
        ev_rot = np.linalg.eigvalsh(self.P[:, :3, :3])[:, -1]
        ev_pos = np.linalg.eigvalsh(self.P[:, 3:, 3:])[:, -1]
        return np.sqrt(np.maximum(ev_pos, 0)), np.degrees(np.sqrt(np.maximum(ev_rot, 0)))

    def solve_factors(self) -> NDArray[np.int64] | None:
        """Projection factors per camera (C,) in the latest joint solve; None before the first."""
        return None if self._last_support is None else self._last_support.factors.copy()

    def image_coverage(self) -> NDArray[np.float64]:
        """Per camera (C,): the share of its image where the run's person keypoints have fallen (coverage.py;
        NaN before any)."""
        return covered_share(self.image_cell_keypoints)

    def unconstrained(self) -> dict[str, str]:
        """{camera id: reason} for the cameras the run cannot calibrate; once a joint solve has run, those it
        did not take (checks.py)."""
        return unconstrained_cameras(self.camera_ids, self.ref_index, self.detections, self.observations,
                                     self.co_observed, solve=self._last_support)

    def poses(self) -> dict[str, NDArray[np.float64]]:
        return {sid: self.T_world_camera[i].copy() for i, sid in enumerate(self.camera_ids)}
