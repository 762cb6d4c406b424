"""Settings of a calibration run. Defaults: reference parameters, "Calibration"."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Final

from server.calibration.refine import INITIAL_SIGMA_DEG, INITIAL_SIGMA_M

# Convergence bounds (engine.solves_agree): not in the reference parameters (the paper stops after a
# fixed 180 s); the target accuracy (0.03 m / 0.3° mean over the cameras at 0.25 m / 10°).
CONVERGED_M: Final = 0.03
CONVERGED_DEG: Final = 0.3
CONVERGED_SIGMA_M: Final = 0.03
CONVERGED_SIGMA_DEG: Final = 0.3


@dataclass(frozen=True)
class CalibrationSettings:
    """Every knob of a run.

    Frameset filter: timestamp span and std (s), keypoint confidence, boxes closer than
    `crowd_gap_px` dropped, at most `max_persons_per_camera`.
    Association: person height range (m), torso-ray segment distance gate (m); the end solve's
    re-association widens the upper height by `reassociation_height_slack`.
    Optimisation: a cycle every `cycle_period_s` of capture time once `min_queued` hypotheses
    wait, `hypotheses_per_cycle` per graph spaced ≥ `min_spacing_m`;
    `robust_k` the narrowest Geman–McClure width, whitened units.
    Stop: after `duration_s` of capture time (None: until stopped), or on convergence when
    `auto_stop`: two consecutive periodic bundle solves solved every camera, no camera moved more
    than `converged_m` / `converged_deg` between them and the latter's σ (largest axis, its marginals
    scaled by its variance of unit weight) is under `converged_sigma_m` / `converged_sigma_deg`
    (engine.solves_agree). The run's result is then the end solve (CalibrationRun finishes the engine).
    """

    max_span_s: float = 0.05
    max_std_s: float = 0.025
    min_confidence: float = 0.6
    crowd_gap_px: float = 100.0
    max_persons_per_camera: int = 10
    height_min_m: float = 1.70
    height_max_m: float = 2.00
    # The end solve's re-association of archived frames (engine.reassociated_frames) takes persons up to
    # height_max_m × (1 + this) (its rays' far bound and the pair check's upper height): the world is in
    # the initial guess's scale (match_initial_scale), which the guess's own error puts a few % off
    # metric, and the height range is metric. Shelf at 0.25 m / 10°: the guess's scale 1.1 % (seed 0)
    # and 3.5 % (seed 4) too large; OpenPose's torsos there imply heights up to 2.06 m at the official
    # scale (95 % of views under 1.99 m), so at 3.5 % a quarter of the views' rays ended short of their
    # person and 73 of the 151 frames associated differently: seed 4's archive, solved from the official
    # poses, 4.11 px held-out with its own scale, 3.95 with the official one.
    # 2-fold CV inside 300–450 (seeds 0–4): trained on 300–375 2.530 -> 2.406 px (seed 4 3.03 -> 2.45),
    # on 376–450 3.425 -> 3.448, mean 2.977 -> 2.927; 10 % (2.2 m): 2.416 / 3.470, every seed alike.
    # The online association and the periodic solves keep height_max_m: they run under poses still
    # settling, where a longer ray meets more of the wrong persons (2.2 m online: fold 376–450 seed 0
    # 3.45 -> 3.81 px; 2.1 m in the periodic solves of a 9-camera lab run from 0.05 m / 2°, 36 s: the
    # one at 22 s put a camera 3.0 m off, 0.57 m without). Shelf's 60 s runs have only the end solve.
    reassociation_height_slack: float = 0.05
    max_segment_distance_m: float = 1.0
    cycle_period_s: float = 0.5
    hypotheses_per_cycle: int = 50
    min_queued: int = 100
    queue_len: int = 2000
    min_spacing_m: float = 0.2
    newer_bias: float = 3.0  # weight of the newest vs the oldest hypothesis when sampling
    robust_k: float = 2.0
    initial_sigma_m: float = INITIAL_SIGMA_M
    initial_sigma_deg: float = INITIAL_SIGMA_DEG
    max_iterations: int = 20
    # Covariance-matching inflation (refine.consistency_inflation), off by default (1.0): at 0.50 m /
    # 20° it took seeds 0, 1, 3 to 0.12–0.23 m / < 1° but let seeds 2, 4, 5 run away (0.6–1.1 m),
    # also with the σ ceiling below (seed 2: 0.57 m vs 0.43 m without).
    inflation_max: float = 1.0  # per-cycle cap of the factor (1: off)
    inflation_ceiling_m: float = 0.10  # inflation never takes a σ above these
    inflation_ceiling_deg: float = 4.0
    duration_s: float | None = None
    auto_stop: bool = False
    converged_m: float = CONVERGED_M
    converged_deg: float = CONVERGED_DEG
    converged_sigma_m: float = CONVERGED_SIGMA_M
    converged_sigma_deg: float = CONVERGED_SIGMA_DEG
    # Bundle adjustment (bundle.py) over an archive of the run's hypotheses: `archive_per_cycle` of
    # those that arrived since the previous cycle are kept (well spread, at most `archive_len`); a
    # solve over up to `bundle_hypotheses` of them (≥ `min_spacing_m` apart) every `bundle_every_s` of
    # capture time (None: never during the run), and over up to `final_bundle_hypotheses` (no spacing)
    # once when the run ends (`bundle_at_end`). A camera with fewer than `bundle_min_factors`
    # projection factors in a solve keeps the filter's estimate.
    # Measured on the simulated lab (seed 0, 0.25 m / 10°, 180 s): the same final solve started at
    # the true poses ends 0.042 m (shape, after a similarity alignment) off with 600 hypotheses and
    # 0.024 m with 1276 — the data's precision, not the solver, sets that error, so the end solve
    # takes every archived hypothesis. The first solve waits 60 s: at 30 s (seed 0) the hypotheses
    # associated under the 0.25 m / 10° guess put a well-seen camera 1.3–1.5 m off, while at 60 s the
    # solve took the run from 0.18–0.20 m to 0.07 m.
    archive_per_cycle: int = 10
    # The solves re-associate archived frames instead (engine.bundle): `archive_frames_per_cycle` of
    # the framesets that gave hypotheses since the previous cycle (at most `archive_frames_len`; 0:
    # the sampled hypotheses instead), associated afresh before each solve (`bundle_rounds` of them at
    # the end, twice that when the resection after them moves a camera). A frameset whose detections
    # repeat an archived one's (engine._archive_arrived) is not archived again. Shelf, the bench's 10
    # replays of frames 300–450 (seed 0): 570 archived frames were 151 distinct ones, each 1–8 times; held-out
    # 451–600, seeds 0–4: 4.007 -> 3.995 px (every seed as good or better), 2-fold CV inside 300–450
    # 2.953 -> 2.933 px (both measured with the archive deduplicated as it fills), and the end solve
    # re-associates a quarter of the frames.
    archive_frames_per_cycle: int = 5
    archive_frames_len: int = 2000
    bundle_rounds: int = 2
    # A bundle's marginals scaled by its variance of unit weight (optimise.variance_factor).
    honest_covariance: bool = True
    archive_len: int = 4000
    bundle_hypotheses: int = 600
    final_bundle_hypotheses: int = 4000
    bundle_min_factors: int = 200
    bundle_every_s: float | None = 60.0
    # After the first, a periodic solve every `bundle_next_s` (None: every `bundle_every_s`), over the
    # newest `final_bundle_hypotheses` of the archive (one round) when `bundle_next_whole`: the
    # convergence test compares consecutive ones. Seed 0, 0.25 m / 10°, 180 s: over a spaced 600 (every
    # 20 s) consecutive solves stepped 0.10–0.34 m to the end; over the whole archive every 30 s, 1 person
    # fired at 121 s (0.025 m true error; the end solve then 0.023 m, at 180 s 0.021 m), 2 persons at
    # 151 s (0.013 m; end solve then 0.014 m, at 180 s 0.011 m), but 0.50 m / 20° not at all (its last
    # check, at 151 s, against 121 s) although it ended 0.013 m off. Every 20 s (checks at 80 — spaced
    # against whole —, 100, 120, 140, 160 s) it fired at 121 s at 0.013 m (step 0.025 m / 0.22°,
    # σ 0.016 m / 0.12°). Their cost: 26–87 s
    # of wall time each (3–4 processes on 2 cores), during which a live run's child takes no framesets
    # (the solves follow watched time, engine.watched_step_s; that pause still counts toward duration_s).
    bundle_next_s: float | None = 20.0
    bundle_next_whole: bool = True
    bundle_at_end: bool = True
    # Resection (resect.py) before every periodic solve after the first, before the end solve, and once
    # after the end solve against the cameras it solved (the end solve again if one moved): each
    # camera but the reference is placed by PnP against the persons the cameras the previous periodic
    # solve solved triangulate without it, and takes that pose when it brings at least
    # `resect_min_inliers` of its archived detections, and `resect_factor` × as many as its current
    # pose, within `resect_gate_px` (median joint reprojection) of a person, and lies within
    # `resect_max_from_initial_m` / `_deg` of its initial guess (False: never).
    resect: bool = True
    resect_gate_px: float = 12.0
    resect_min_inliers: int = 30
    resect_factor: float = 1.5
    resect_max_from_initial_m: float = 2.0
    resect_max_from_initial_deg: float = 60.0
    seed: int = 0

    def for_reassociation(self) -> CalibrationSettings:
        """These settings as the end solve's re-association of the archived frames uses them
        (engine.reassociated_frames(final=True)): height_max_m widened by reassociation_height_slack."""
        return replace(self, height_max_m=self.height_max_m * (1.0 + self.reassociation_height_slack))
