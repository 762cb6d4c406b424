"""Stage 7: resection — a camera the association cannot reach is placed from the persons the rest
of the rig triangulates.

The association (associate.py) gates torso rays at 1 m: a camera whose guess is 15–20° off sees
every person about 1.5 m from where the other cameras put them, so none of its detections joins a
hypothesis, no factor ever touches it, and it keeps its guess however long people walk past it
(simulated lab, 0.50 m / 20°, seed 2: four cameras without a single factor after 100 s). Its pose
is then a PnP problem whose correspondences are unknown only among the few persons of each frame:

    pairs = candidate_pairs(...)        # every (its detection, a person triangulated without it)
    found = resect(pairs, gate_n, rng)  # RANSAC over pairs, OpenCV SQPnP per sample, LM refinement

A sample is a few pairs from different frames (one skeleton alone is nearly planar); a pose is
scored by how many of the camera's detections it brings within `gate_n` (normalised units, median
over the joints) of some person; the best is refined over its inliers. The engine (engine.py)
adopts a resected pose only when it explains clearly more of the camera's detections than the
current one does (more_inliers), so a camera the solves placed well is left as it is.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from server.calibration.config import CalibrationSettings
from server.calibration.filter import CalibrationDetections
from server.calibration.hypotheses import Hypothesis
from server.calibration.landmarks import projection_matrices, reprojection_norm, triangulate
from server.calibration.lie import angle_deg, invert
from server.calibration.optimise import stack_observations

# A pair needs this many joints seen in both (3D person and detection) to count: a third of the 17,
# enough that the median over them is not one limb's.
MIN_PAIR_JOINTS: Final = 6
# RANSAC: samples of SAMPLE_PAIRS pairs from as many frames (one skeleton alone is nearly planar; three
# persons at three places fix the pose well); SAMPLES of them draw an all-right sample with
# probability 1 − (1 − H⁻³)^SAMPLES: > 99.99 % up to H = 3 persons per frame, 26 % with 10 (there the
# frame weighting, the refinement's growth and the next solve's new try carry it); scoring on at most SCORE_DETECTIONS
# detections keeps a sample's cost bounded in a crowded archive (the refinement counts all).
SAMPLE_PAIRS: Final = 3
SAMPLES: Final = 300
SCORE_DETECTIONS: Final = 400
# The refinement: at most REFINE_PASSES rounds of LM over the inliers' joints within REFINE_JOINT_GATE
# × the pair gate (a review's probe: with 10 persons in view, two rounds left 0.67 m errors that ten
# rounds took to 0.000 m in 4 of 5 seeds).
REFINE_PASSES: Final = 10
REFINE_JOINT_GATE: Final = 2.0


@dataclass(frozen=True)
class Pairs:
    """N candidate correspondences of one camera: a person's joints triangulated by other cameras
    (xyz_world_m (N, 17, 3)) and one of the camera's detections of the same frame (xn (N, 17, 2)
    normalised); valid (N, 17) joints present in both; detection (N,) an id of the detection (pairs
    of one detection share it); frame (N,) the frame's index."""

    xyz_world_m: NDArray[np.float64]
    xn: NDArray[np.float64]
    valid: NDArray[np.bool_]
    detection: NDArray[np.int64]
    frame: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.detection.shape[0])


@dataclass(frozen=True)
class Resection:
    """A resected pose T_world_camera (4, 4) and the detections it explains (inliers)."""

    T_world_camera: NDArray[np.float64]
    inliers: int


def joint_errors(T_world_camera: NDArray[np.float64], pairs: Pairs) -> NDArray[np.float64]:
    """Reprojection error (N, 17) of every pair's joints (normalised units) under the camera pose
    T_world_camera (4, 4); NaN where a joint is not valid or not in front of the camera
    (landmarks.reprojection_norm with the pairs as N one-view hypotheses)."""
    err = reprojection_norm(pairs.xyz_world_m, pairs.xn[:, None], projection_matrices(T_world_camera[None]))[:, 0]
    return np.where(pairs.valid, err, np.nan)


def pair_errors(T_world_camera: NDArray[np.float64], pairs: Pairs) -> NDArray[np.float64]:
    """Median joint reprojection error (N,) of each pair (normalised units) under the camera pose
    T_world_camera (4, 4); inf where fewer than MIN_PAIR_JOINTS joints are valid and in front."""
    err = joint_errors(T_world_camera, pairs)
    enough = np.isfinite(err).sum(axis=1) >= MIN_PAIR_JOINTS
    med = np.full(pairs.n, np.inf)
    if np.any(enough):
        med[enough] = np.nanmedian(err[enough], axis=1)
    return med


def inlier_detections(errors: NDArray[np.float64], detection: NDArray[np.int64], gate_n: float) -> int:
    """How many distinct detections have a pair within gate_n (errors (N,) from pair_errors)."""
    return int(np.unique(detection[errors < gate_n]).size)


def best_pairs(errors: NDArray[np.float64], detection: NDArray[np.int64], gate_n: float) -> NDArray[np.int64]:
    """Indices of the pairs within gate_n that are their detection's best (one person per detection)."""
    ok = np.flatnonzero(errors < gate_n)
    if ok.size == 0:
        return ok
    order = ok[np.lexsort((errors[ok], detection[ok]))]  # by detection, then error
    first = np.ones(order.size, dtype=bool)
    first[1:] = detection[order][1:] != detection[order][:-1]
    return np.sort(order[first])


def solve_pnp(
    xyz_world_m: NDArray[np.float64], xn: NDArray[np.float64], T_guess: NDArray[np.float64] | None = None,
) -> NDArray[np.float64] | None:
    """T_world_camera (4, 4) from M points (M, 3) and their normalised images (M, 2): SQPnP, or
    Levenberg–Marquardt from T_guess when one is given; None when OpenCV finds nothing or refuses
    the points (fewer than 4, coincident or collinear ones raise in SQPnP)."""
    if xyz_world_m.shape[0] < 4 or not (np.all(np.isfinite(xyz_world_m)) and np.all(np.isfinite(xn))):
        return None
    obj = np.ascontiguousarray(xyz_world_m, dtype=np.float64)
    img = np.ascontiguousarray(xn, dtype=np.float64)
    K = np.eye(3)
    try:
        if T_guess is None:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
            if not ok:
                return None
        else:
            T_camera_world = invert(T_guess[None])[0]
            rvec, _ = cv2.Rodrigues(T_camera_world[:3, :3])
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, T_camera_world[:3, 3].reshape(3, 1).copy())
        R, _ = cv2.Rodrigues(rvec)
    except cv2.error:
        return None
    T_camera_world = np.eye(4)
    T_camera_world[:3, :3], T_camera_world[:3, 3] = R, np.ravel(tvec)
    if not np.all(np.isfinite(T_camera_world)):
        return None
    return invert(T_camera_world[None])[0]


def resect(
    pairs: Pairs, gate_n: float, rng: np.random.Generator, samples: int = SAMPLES,
    accept: Callable[[NDArray[np.float64]], bool] | None = None,
) -> Resection | None:
    """The camera pose that brings the most of its detections within gate_n of a person (RANSAC over
    pairs, see the module docstring), among the poses `accept` allows (default: any); None without
    enough pairs in enough frames, or without an accepted pose.

    A sample's pairs are drawn with weight 1 / (pairs of their frame): every frame alike, and within
    a frame of H persons the right pair of a detection is one of H. Poses are scored on at most
    SCORE_DETECTIONS detections (with all their pairs); the best is refined over its inliers until
    their count stops growing (at most REFINE_PASSES), on the joints within REFINE_JOINT_GATE × gate_n
    only, so that one limb given to the wrong person does not pull the pose."""
    usable = np.flatnonzero(pairs.valid.sum(axis=1) >= MIN_PAIR_JOINTS)
    if usable.size < SAMPLE_PAIRS or np.unique(pairs.frame[usable]).size < SAMPLE_PAIRS:
        return None
    _, inverse, per_frame = np.unique(pairs.frame[usable], return_inverse=True, return_counts=True)
    weight = 1.0 / per_frame[inverse]
    weight /= weight.sum()
    detections = np.unique(pairs.detection[usable])
    if detections.size > SCORE_DETECTIONS:
        detections = rng.choice(detections, SCORE_DETECTIONS, replace=False)
    score_pairs = _subset(pairs, usable[np.isin(pairs.detection[usable], detections)])
    best_T, best = None, -1
    for _ in range(samples):
        pick = rng.choice(usable, SAMPLE_PAIRS, replace=False, p=weight)
        if np.unique(pairs.frame[pick]).size < SAMPLE_PAIRS:
            continue
        T = solve_pnp(*_points(pairs, pick))
        if T is None or (accept is not None and not accept(T)):
            continue
        n = inlier_detections(pair_errors(T, score_pairs), score_pairs.detection, gate_n)
        if n > best:
            best_T, best = T, n
    if best_T is None:
        return None
    T = best_T
    count = inlier_detections(pair_errors(T, pairs), pairs.detection, gate_n)
    for _ in range(REFINE_PASSES):
        inl = best_pairs(pair_errors(T, pairs), pairs.detection, gate_n)
        refined = solve_pnp(*_points(pairs, inl, T, REFINE_JOINT_GATE * gate_n), T_guess=T)
        if refined is None or (accept is not None and not accept(refined)):
            break
        n = inlier_detections(pair_errors(refined, pairs), pairs.detection, gate_n)
        if n < count:
            break
        T, grew, count = refined, n > count, n
        if not grew:
            break
    return Resection(T, count)


def more_inliers(found: int, current: int, min_inliers: int, factor: float) -> bool:
    """Adopt a resection that explains `found` detections where the current pose explains `current`:
    at least min_inliers, and factor × as many as now."""
    return found >= min_inliers and found >= factor * max(current, 1)


def plausible(T_found: NDArray[np.float64], T_initial: NDArray[np.float64], max_m: float, max_deg: float) -> bool:
    """A resected pose (4, 4) no farther from the camera's initial guess (4, 4) than max_m and
    max_deg: persons seen from behind and the mirror image of the rig can explain a few dozen
    detections too (simulated lab, 0.50 m / 20°, seed 2: a camera resected 6.9 m / 78° from its
    guess on 44 detections; the next solve's resection, 128 detections, put it back)."""
    d = invert(T_initial[None])[0] @ T_found
    return bool(np.linalg.norm(d[:3, 3]) <= max_m and angle_deg(d[None, :3, :3])[0] <= max_deg)


def _subset(pairs: Pairs, idx: NDArray[np.int64]) -> Pairs:
    return Pairs(pairs.xyz_world_m[idx], pairs.xn[idx], pairs.valid[idx], pairs.detection[idx], pairs.frame[idx])


def _points(
    pairs: Pairs, idx: NDArray[np.int64], T_world_camera: NDArray[np.float64] | None = None,
    joint_gate_n: float = np.inf,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The valid joints of the pairs idx as PnP points (M, 3) and images (M, 2); with a pose, only
    those in front of it within joint_gate_n."""
    sub = _subset(pairs, idx)
    v = sub.valid
    if T_world_camera is not None:
        with np.errstate(invalid="ignore"):
            v = v & (joint_errors(T_world_camera, sub) < joint_gate_n)
    return sub.xyz_world_m[v], sub.xn[v]


def persons_without(
    xn: NDArray[np.float64], conf: NDArray[np.float64], T_world_camera: NDArray[np.float64],
    trusted: NDArray[np.bool_], camera: int, focal_px: NDArray[np.float64], gate_px: float,
) -> NDArray[np.float64]:
    """Joints (H, 17, 3) of H hypotheses (xn (H, C, 17, 2), conf (H, C, 17)) triangulated by the
    trusted cameras (C,) other than `camera`; a person whose joints do not reproject within gate_px
    (median over its joints) in every view used is all NaN (a mixed hypothesis, or one of a camera
    the last solve placed badly)."""
    use = conf * (trusted & (np.arange(conf.shape[1]) != camera))[None, :, None]
    P = projection_matrices(T_world_camera)
    xyz = triangulate(xn, use, P)
    err_px = reprojection_norm(np.nan_to_num(xyz), xn, P) * focal_px[None, :, None]
    seen = (use > 0) & np.isfinite(xyz[:, None, :, 0])
    with warnings.catch_warnings():  # views a person is not seen in: all NaN, median NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        view_med = np.nanmedian(np.where(seen, err_px, np.nan), axis=2)  # (H, C), NaN = view unused
    bad = np.any(np.isfinite(view_med) & (view_med > gate_px), axis=1)
    bad |= np.isfinite(xyz[..., 0]).sum(axis=1) < MIN_PAIR_JOINTS
    return np.where(bad[:, None, None], np.nan, xyz)


def candidate_pairs(
    xyz_world_m: NDArray[np.float64], person_frame: NDArray[np.int64],
    frames: Sequence[CalibrationDetections], camera: int,
) -> Pairs:
    """Every (person, detection of `camera` in the person's frame) pair: persons xyz_world_m
    (H, 17, 3) (all NaN: not usable) of frames person_frame (H,) into `frames`."""
    usable = np.isfinite(xyz_world_m[..., 0]).sum(axis=1) >= MIN_PAIR_JOINTS
    X, x, v, d, fr = [], [], [], [], []
    offset = 0
    for f, det in enumerate(frames):
        rows = np.flatnonzero(det.camera == camera)
        persons = np.flatnonzero((person_frame == f) & usable)
        if rows.size and persons.size:
            p, r = np.repeat(persons, rows.size), np.tile(rows, persons.size)
            X.append(xyz_world_m[p])
            x.append(det.xn[r])
            v.append(np.isfinite(xyz_world_m[p][..., 0]) & (det.conf[r] > 0))
            d.append(offset + r)
            fr.append(np.full(p.size, f))
        offset += det.n
    if not X:
        return Pairs(np.zeros((0, 17, 3)), np.zeros((0, 17, 2)), np.zeros((0, 17), dtype=bool),
                     np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    return Pairs(np.concatenate(X), np.concatenate(x), np.concatenate(v), np.concatenate(d).astype(np.int64),
                 np.concatenate(fr).astype(np.int64))


def resect_rig(
    frames: Sequence[CalibrationDetections], hyps: Sequence[Hypothesis], person_frame: NDArray[np.int64],
    T_world_camera: NDArray[np.float64], T_initial: NDArray[np.float64], trusted: NDArray[np.bool_],
    ref_index: int, focal_px: NDArray[np.float64], settings: CalibrationSettings, rng: np.random.Generator,
) -> list[tuple[int, int, Resection]]:
    """Every camera but the reference (ref_index) resected against the persons of hyps (person_frame
    (H,) their index into frames) triangulated under T_world_camera (C, 4, 4) by the trusted cameras
    (C,) other than it: (camera, detections its current pose explains, the resection) for those whose
    resection explains clearly more (more_inliers) and lies near their guess T_initial (C, 4, 4;
    plausible). Nothing when fewer than 2 cameras are trusted."""
    s = settings
    if trusted.sum() < 2 or not hyps:
        return []
    obs = stack_observations(hyps, T_world_camera.shape[0])
    out = []
    for c in range(T_world_camera.shape[0]):
        if c == ref_index:
            continue
        xyz = persons_without(obs.xn, obs.conf, T_world_camera, trusted, c, focal_px, s.resect_gate_px)
        pairs = candidate_pairs(xyz, person_frame, frames, c)
        if pairs.n == 0:
            continue
        gate_n = s.resect_gate_px / focal_px[c]
        current = inlier_detections(pair_errors(T_world_camera[c], pairs), pairs.detection, gate_n)
        T0 = T_initial[c]

        def near_guess(T: NDArray[np.float64], T0: NDArray[np.float64] = T0) -> bool:
            return plausible(T, T0, s.resect_max_from_initial_m, s.resect_max_from_initial_deg)

        res = resect(pairs, gate_n, rng, accept=near_guess)
        if res is not None and more_inliers(res.inliers, current, s.resect_min_inliers, s.resect_factor):
            out.append((c, current, res))
    return out
