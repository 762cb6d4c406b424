"""Stage 6: joint refinement (bundle adjustment) over the hypotheses accumulated during a run.

The online cycles see 50 hypotheses at a time and the filter fuses their results as if each cycle's
data were new, although the queue hands the same hypotheses to many cycles: the filter's σ shrinks
faster than the information really grows, and the estimate freezes with the error it has then.
The bundle adjustment solves one graph over a well-spread sample of the whole run (the archive),
with only a weak prior on the poses (for conditioning, not for information), so the result rests
on the data alone. Between two solves, views whose reprojection stays far off (mixed hypotheses:
another person's detection, associated under the poorer estimate of the time) are dropped, and so
are single keypoints whose residual is more than OBSERVATION_GATE σ of what the keypoints really
scatter (the solve's variance of unit weight), e.g. a bottom-up detector's limb given to the wrong
person or side.

    res = bundle_adjust(hyps, T_est, ref_index, focal_px, robust_k=2.0)
    res.T_world_camera, res.cov, res.views_dropped
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
from numpy.typing import NDArray

from server.calibration.hypotheses import Hypothesis
from server.calibration.optimise import (
    CycleResult,
    reprojection_px,
    solve_cycle,
    stack_observations,
    whitened_sq_dense,
)
from server.calibration.refine import pose_covariance

# The pose prior of the bundle adjustment: wide against any plausible initial error, present only so
# that a camera few hypotheses see keeps a well-conditioned information matrix.
PRIOR_SIGMA_M: Final = 1.0
PRIOR_SIGMA_DEG: Final = 30.0
# A view (one hypothesis in one camera) is dropped when its median joint reprojection error exceeds
# OUTLIER_FACTOR × the median over all views and OUTLIER_MIN_PX.
OUTLIER_FACTOR: Final = 4.0
OUTLIER_MIN_PX: Final = 8.0
# A landmark prior far wider than any room: only keeps the marginals computable when the robust kernel
# has switched off all views of a joint (at 0.50 m / 20°, seed 0, the end solve's marginals failed
# without it and the run reported the pose prior's 1 m / 30° as its σ).
LANDMARK_PRIOR_SIGMA_M: Final = 10.0
# A single observation (one joint in one view) is dropped when its whitened residual exceeds this
# many σ of the solve's actual keypoint scatter (its keypoint covariance × the variance of unit weight;
# χ²₂ beyond 3² has a 1.1 % tail). The robust kernel alone does not do it: its width is in units of the
# claimed covariances, which OpenPose on Shelf overstates ≈ 4.5× in σ (≈ 9 actual σ, ≈ 40 px), so the
# 10–40 px limb mix-ups of its bottom-up detections kept almost their full quadratic weight. Chosen by
# a 2-fold cross-validation inside Shelf's calibration frames (end solve on 300–375, median keypoint
# reprojection on 376–450 and the reverse, seeds 0–2; the official calibration: 2.82 px): without the
# gate 3.40 px, with it 3.09 / 3.03 / 3.05 px at 2.5 / 3 / 4 σ (a per-camera σ: 3.04 px at 3 σ).
# Narrowing the kernel itself to 2 actual σ did better there (2.88 px) but took the simulated lab's
# 60 s runs from 0.055 to 0.107 m (a weakly seen camera slid 0.5 m); the gate leaves them as they were.
OBSERVATION_GATE: Final = 3.0
# ... and only when it is also over this many pixels (the view gate's floor, halved): with exact
# keypoints the actual scatter is rounding noise, and a multiple of it would gate good observations.
OBSERVATION_GATE_MIN_PX: Final = 4.0
# After the first round, the Geman–McClure width is at most this many σ of the previous solve's actual
# keypoint scatter (√ variance of unit weight, in the claimed-σ units the kernel works in). robust_k's
# 2 claimed σ are ≈ 9.6 actual σ on Shelf (variance of unit weight ≈ 0.043 after the first round) but
# 4.6 in the simulated lab (≈ 0.19), whose keypoint noise is closer to Gaussian: any narrowing there
# costs precision (3 actual σ from the second round: 0.057 -> 0.070 m over 60 s × 2 seeds; 2 σ in the
# last round only: 0.065 m), so the cap sits above the lab's width and leaves it as it was. Shelf's
# 2-fold cross-validation (see OBSERVATION_GATE): 2.99 -> 2.94 px at 5 σ (4 σ: 2.93, 3 σ: 2.90).
KERNEL_MAX_ACTUAL_SIGMA: Final = 5.0
# The solve's factors take keypoints from this confidence up (the reference parameters' threshold), also
# where the run's filter admits lower ones: on Shelf it is 0.5 (bench calib SHELF_MIN_CONFIDENCE) so that
# the reference camera's persons, whose hips OpenPose scores 0.54 in the median, pass and associate; their
# keypoints under 0.6 then serve the association but not the poses. Shelf CV (see OBSERVATION_GATE): 2.94 ->
# 2.93 px with the kernel cap (2.99 -> 2.98 without; with 2 actual σ in the last round 2.89 -> 2.85);
# held-out 451-600: 4.03 -> 3.99 px. The simulated lab filters at 0.6 already, so nothing changes there.
BUNDLE_MIN_CONFIDENCE: Final = 0.6
# Tried and left out: rescaling each joint type's covariances by its own variance of unit weight from the
# second round (variance components, residuals corrected for the landmark's 3 dof; OpenPose's eyes
# scatter ≈ 0.3×, its hips ≈ 2× the mean). Shelf's 2-fold CV (engines run on 300–375 or 376–450,
# seeds 0–4; official 2.49 / 3.15 px) split: 376–450 3.43 -> 3.38 px on all seeds, 300–375 2.51 -> 2.73
# (seed 4 slid to 0.36 m / 7°; the other four 2.42 -> 2.47); held-out 451–600 4.01 -> 3.96 px.
# Re-measured with the frame archive deduplicated (per-joint median whitened residual over the overall
# one, clipped to 0.1–10×, from the second round): trained on 300–375 2.53 -> 2.56 px (seed 1 2.46 -> 2.59),
# on 376–450 3.42 -> 3.38 (every seed better), mean 2.977 -> 2.971: still split, still out.
# Also left out, Shelf (with the end solve's wider height range: 2-fold CV seeds 0–4 2.406 / 3.448 px, mean
# 2.927, held-out 451–600 3.96; seed 0 alone 2.379 / 3.442 / 3.960):
# - COCO's per-joint keypoint σ (its OKS constants: eyes and nose 0.4×, ears 0.5×, hips 1.6× their mean)
#   on the covariances: CV 2.450 / 3.459 (mean 2.955), held-out 3.92 (3.915–3.924 by seed). Both folds
#   worse and the CV decides, so it stays out.
# - Bone-length range factors between a hypothesis' limb joints (api.joints' reference bone statistics),
#   seed 0: CV 2.58 / 3.38, held-out 4.24 (σ × 0.3: 2.77 / 3.35 / 4.50).
# - Each hypothesis' covariances × (hypotheses within 0.3 m)^p, to weigh a standing person no more than a
#   passing one, seed 0: p = 0.5 2.373 / 3.439 / 3.957 (≤ 0.006 px better on one seed: noise, not worth a
#   setting), p = 1 2.551 / 3.338 / 3.973.
# - More rounds of view and observation gating (3), seeds 0–4: 5 rounds 2.417 / 3.424 (mean 2.920), 8 rounds
#   2.422 / 3.425: split between the folds, within 0.01 px of the mean.
# - Another kernel in the bundle's solves at the same width, seed 0 (2.379 / 3.442): Cauchy 2.411 / 3.437,
#   Huber 2.376 / 3.473, Tukey 2.361 / 3.446 (the folds split again).
# - Each camera's covariances rescaled by its median whitened residual over the overall one after each round
#   (per-camera variance components; ratios 0.6–1.9), seed 0: 2.370 / 3.460.
# - Each view's covariances × (its person's depth in that camera / the median)^(−2p), i.e. a keypoint σ that
#   shrinks with the person's image size, seeds 0–4: p = 1 2.419 / 3.467, p = 0.5 2.411 / 3.437, p = −0.5
#   2.407 / 3.451; from the torso's image length instead of the depth, p = 1: 2.408 / 3.446. The weights
#   barely move the result.
# - BUNDLE_MIN_CONFIDENCE 0.7, seeds 0–4: 2.386 / 3.560 (mean 2.973).
# - No confidence weighting: every keypoint given the median claimed covariance, seeds 0–4: CV 2.390 / 3.441
#   (mean 2.916), held-out 3.980. Both folds within 0.02 px, the held-out frames worse: out.
# - Without the face's five keypoints, seeds 0–4: 2.587 / 3.668, held-out 4.24. Without other joint types,
#   seeds 0–4 (CV mean; held-out): hips 2.426 / 3.498 (2.962; 3.961), knees and ankles 2.606 / 3.451 (3.028;
#   3.995), elbows and wrists 2.504 / 3.589 (3.047; 4.381), wrists 2.393 / 3.393 (2.893; 4.049). Only the wrists'
#   CV improves, and their held-out frames get worse, as with the side weighting below: the window's two
#   places reward it. Every joint type carries information the held-out frames need.
# - Each image region weighed alike: every keypoint's covariance × (keypoints of its camera in its image cell /
#   that camera's median over occupied cells)^p, counted over the solve's hypotheses, cells of c normalised
#   units. Seeds 0–4 (CV mean; held-out): p = 1, c = 0.05 (≈ 53 px on Shelf) 2.289 / 3.353 (2.821; 3.937); c = 0.1
#   2.874, 3.937; c = 0.2 2.836, 3.931; p = 0.5 2.884, 3.963; p = 1.5 2.846, 3.934; p = 2 2.849, 4.112 (every seed
#   4.08–4.17); only dense cells weighed down (the factor at least 1), p = 1, c = 0.05: 2.875, 3.948. The best
#   Shelf result of all the variants here (every fold of every seed better than without, the held-out gap to the
#   official 3.888 from 0.073 to 0.049 px), but it costs the simulated lab, whose keypoints are unbiased and
#   informative wherever they fall: 180 s, 2 persons, seeds 0–1, p = 1, c = 0.05: 0.0133 m / 0.106° against
#   0.0110 m / 0.079°, and the convergence test fired in 1 of the 2 runs (2 of 2 without). Not taken: it does not
#   reach the Shelf target, and adopting it means re-measuring the whole protocol (≈ 110 min here).
# - The reference camera's keypoints from 0.5 (its detector's torso scores sit under 0.6, see bench calib
#   SHELF_MIN_CONFIDENCE) in the solve, the other cameras' from 0.6, seeds 0–4: 2.395 / 3.507, held-out 4.003
#   (from 0.55: 2.405 / 3.505, 3.991).
# - Weighing a paired joint by the side of the body it is on. From the first round's landmarks, take the
#   torso's left–right axis and each camera's direction from the torso. A left or right joint is on the
#   far side when its side points away from that camera (cosine > t). Under the official calibration
#   (frames 300–600) such far-side joints reproject at a 5.1 px median at t = 0.5. Joints with a cosine
#   under 0.5 either way reproject at 3.2–3.4 px, and near-side ones over 0.5 at 4.4 px. Seeds 0–4:
#   - dropped at t = 0.5: CV 2.397 / 3.340 (mean 2.869), held-out 4.08;
#   - covariances × 2.5 at t = 0.5: 2.407 / 3.408, held-out 3.99;
#   - covariances × 4 at t = 0.3: 2.376 / 3.401, held-out 4.00.
#   Both folds get better and the held-out frames worse: the window's own frames share its two places
#   and the way its people face the cameras there, so the CV rewards fitting them. It is left out because
#   it makes the measure the issue names worse.
# - A level floor: every ankle landmark tied to one floor height (free, shared by the solve) in world z,
#   σ 0.01 / 0.02 / 0.05 m, Geman–McClure at 2 σ (lifted feet), seed 0: CV 2.328 / 3.410, 2.328 / 3.416,
#   2.348 / 3.414 (mean 2.869–2.881 against 2.910), held-out 3.959 / 3.955 / 3.941. Both folds a little
#   better, the held-out gap to the official calibration (3.888) barely narrower, and the gain rests on
#   the reference camera's orientation being exact (the protocol's, not a tape-measured one's): a
#   reference tilted in its guess would bend every other camera to level a floor it sees tilted. Out.
#   Without it ours already puts the window's ankles on a plane as flat as the official poses do (0.009 m
#   RMS about it), tilted 2.4° against their 1.6°.
# - Not a cause: the cameras' time offsets. Each camera's leave-one-out residual (official calibration,
#   frames 300–600) regressed on its keypoints' image velocity gives offsets of 0.04–0.06 frames (≈ 0.1 px
#   at the median 2 px/frame), and the residuals of fast keypoints are no larger than those of slow ones.
# - Not worth a motion model tying a person's joints across frames: OpenPose's errors are not independent
#   from frame to frame. A joint's reprojection residual (official calibration, frames 300–600, persons
#   matched between frames by their torso centre) correlates 0.80 / 0.86 (x / y) with its own 1 frame
#   later, 0.54 / 0.63 at 5 frames and still 0.31 / 0.43 at 25 frames (1 s): the window's 151 frames hold
#   the information of a few dozen independent ones, and averaging them over time removes no bias.
# - Not one camera's error: against the official calibration (after a similarity alignment) ours turns
#   cameras 1–4 about their optical axes by +0.89, +0.66, +0.25, −0.66° (seeds 0, 1, 4 within 0.05°),
#   other axes ≤ 0.57°, centres ≤ 2.7 cm apart. Giving any one camera the official rotation about its axis,
#   the rest ours, is no better held-out (seed 0: 3.952 for camera 4, 3.97–4.18 for the others, against
#   3.957 for ours aligned and 3.960 as solved; the DLT is not similarity-invariant): the poses are one
#   coherent fit of the window's detections.
# Where the gap is (seed 0, held out 451–600, median px official / ours): cameras 0–4 3.31 / 3.40, 3.50 /
# 3.49, 3.90 / 3.89, 4.28 / 4.48, 4.89 / 5.48; on 300–450 ours fits every camera better (2.71 against 2.91
# in all). Consistent over seeds (rotation 0.65 ± 0.005° from the official): the end solve fits what the
# calibration window's detections have in common, which the held-out frames do not share.
# What they do not share is where the people are. The window's 283 person hypotheses (associated under
# the official calibration) stand at two places: 246 of them in two 0.5 m floor cells, around (0, 0) and
# (1, −0.5) m; the held-out frames' 429 spread over ten or more cells. In the images the window covers
# x/w 0.49–0.71 of camera 1 and 0.51–0.71 of camera 4 (5–95 %), the held-out frames 0.19–0.86 and
# 0.28–0.95, and the reference camera sees 251 usable keypoints in the window against 2251 held out.
# Split by each camera's window x-range (seed 0), the held-out gap is 3.804 / 3.844 px inside it and
# 4.033 / 4.165 outside: the poses fit two standing places well and extrapolate to the rest of the room
# worse than a checkerboard calibration that covered it; no weighting of the window's detections adds
# the places it lacks. The ground truth of 300–450 says the same: it holds two actors, and each stays
# within 0.4 m (actor 1's mid-hip at x −0.10–0.04, y −0.27–0.11 m; actor 3's at 0.97–1.19, −0.57–0.12 m,
# 79 frames). Nor does the filter hide a third place: the window's persons it drops (hips or shoulders
# under 0.5) stand at the same two in the images, and the few single-camera ones it keeps at the image
# edges (camera 1 x/w 0.13, camera 0 0.12–0.17) have no partner in another camera to associate with.
# How close the method comes with windows that do spread (seeds 0–2, median px ours / official, as a check of
# the method, not used to choose anything): calibrated on 451–525 and scored on 526–600 4.074 / 4.072, the
# reverse 3.690 / 3.664; calibrated on 300–600, scored on 451–600 (in-sample) 3.753 / 3.888. Out of sample
# the official calibration is matched within 0.03 px, not beaten: it is a good one.


def gated_observations(
    res: CycleResult, hyps: Sequence[Hypothesis], focal_px: NDArray[np.float64], gate: float, min_px: float,
) -> NDArray[np.bool_] | None:
    """Observations (H, C, 17) of the solve `res` over hyps whose whitened residual is over `gate` σ
    of the solve's actual keypoint scatter and whose reprojection error is over min_px (focal_px (C,));
    None when the solve has no landmarks or variance factor."""
    vf = res.variance_factor
    if res.xyz_world_m is None or res.used is None or not np.isfinite(vf) or vf <= 0:
        return None
    obs = stack_observations(hyps, res.T_world_camera.shape[0])
    d2 = whitened_sq_dense(res.xyz_world_m, obs, res.T_world_camera, res.used)
    px = reprojection_px(res.xyz_world_m, obs, res.T_world_camera, focal_px, res.used)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d2) & (d2 > vf * gate**2) & (px > min_px)


def without_observations(hyp: Hypothesis, drop: NDArray[np.bool_]) -> Hypothesis:
    """The hypothesis with the joints drop (V, 17) marks set to no observation (confidence 0)."""
    return replace(hyp, conf=np.where(drop, 0.0, hyp.conf))


@dataclass(frozen=True)
class BundleResult:
    """The last round's solve (poses, marginals, factors per camera, co-observation, its reprojection
    error after), the mean reprojection error (px) before the first round, the hypotheses of the final
    round, how many views were dropped as outliers and how many single observations were gated."""

    solve: CycleResult
    reproj_px_before: float
    hypotheses: int
    views_dropped: int
    observations_gated: int = 0


def outlier_views(
    view_px: NDArray[np.float64], factor: float, min_px: float
) -> NDArray[np.bool_]:
    """Outlier views: view_px (any shape, e.g. (H, C)) median reprojection error per view (px, NaN =
    none); True where it is over max(factor × median, min_px)."""
    ok = np.isfinite(view_px)
    if not np.any(ok):
        return np.zeros(view_px.shape, dtype=bool)
    gate = max(factor * float(np.median(view_px[ok])), min_px)
    return ok & (view_px > gate)


def without_views(hyp: Hypothesis, drop: NDArray[np.bool_]) -> Hypothesis | None:
    """The hypothesis without the views drop (V,) marks (None when fewer than 2 remain)."""
    keep = ~drop
    if keep.sum() < 2:
        return None
    return replace(hyp, camera=hyp.camera[keep], xn=hyp.xn[keep], conf=hyp.conf[keep], cov_n=hyp.cov_n[keep],
                   track_id=hyp.track_id[keep])


def kernel_width(robust_k: float, variance_factor: float, max_actual_sigma: float) -> float:
    """The narrowest Geman–McClure width (whitened units of the claimed keypoint covariances) of a round
    after one whose variance of unit weight is variance_factor: robust_k, capped at max_actual_sigma σ of
    the actual scatter (robust_k when the variance factor is unknown)."""
    if not np.isfinite(variance_factor) or variance_factor <= 0:
        return robust_k
    return float(min(robust_k, max_actual_sigma * np.sqrt(variance_factor)))


def bundle_adjust(
    hyps: Sequence[Hypothesis], T_est: NDArray[np.float64], ref_index: int, focal_px: NDArray[np.float64],
    robust_k: float, max_iterations: int = 50, rounds: int = 3,
) -> BundleResult:
    """Refine all poses T_est (C, 4, 4) against every hypothesis in hyps at once (the reference fixed,
    the reference–farthest-camera distance pinned as in the cycles). `rounds` solves, each followed by
    dropping the outlier views of the solution and the observations over OBSERVATION_GATE; from the
    second round the kernel is at most KERNEL_MAX_ACTUAL_SIGMA of the previous round's actual scatter.
    Keypoints under BUNDLE_MIN_CONFIDENCE have no factor."""
    C = T_est.shape[0]
    P_prior = np.broadcast_to(pose_covariance(PRIOR_SIGMA_M, PRIOR_SIGMA_DEG), (C, 6, 6)).copy()
    current = [without_observations(h, h.conf < BUNDLE_MIN_CONFIDENCE) for h in hyps]
    T = T_est
    dropped = gated = 0
    before = float("nan")
    k = robust_k
    for r in range(rounds):
        res = solve_cycle(current, T, P_prior, ref_index, focal_px, k, max_iterations, LANDMARK_PRIOR_SIGMA_M)
        k = kernel_width(robust_k, res.variance_factor, KERNEL_MAX_ACTUAL_SIGMA)
        if r == 0:
            before = res.reproj_px_before
        T = res.T_world_camera
        if r == rounds - 1 or res.view_px is None:
            break
        drop = outlier_views(res.view_px, OUTLIER_FACTOR, OUTLIER_MIN_PX)  # (H, C)
        bad = gated_observations(res, current, focal_px, OBSERVATION_GATE, OBSERVATION_GATE_MIN_PX)  # (H, C, 17)
        if bad is not None:
            bad &= ~drop[:, :, None]  # those go with their whole view
        if not np.any(drop) and (bad is None or not np.any(bad)):
            break
        nxt = []
        for h, hyp in enumerate(current):
            d = drop[h, hyp.camera]
            dropped += int(d.sum())
            kept = hyp
            if bad is not None and np.any(bad[h]):
                gated += int(bad[h].sum())
                kept = without_observations(kept, bad[h, hyp.camera])
            kept = without_views(kept, d) if np.any(d) else kept
            if kept is not None:
                nxt.append(kept)
        current = nxt
    return BundleResult(res, before, len(current), dropped, gated)
