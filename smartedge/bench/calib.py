"""`smartedge bench calib`: online extrinsic calibration on the simulated 20-camera lab and on Shelf.

Simulated lab: framesets are built in-process from the simulated detector (edge_client.sim World
"lab" + TopDownPerception) and fed to the same CalibrationRun the server uses; the simulator's
person id rides as each percept's track id, only to count mixed hypotheses (association ignores
it). Initial guess: the true poses with every camera but the reference (cam_0, fixed) moved by
`--init-m` in a random direction and rotated by `--init-deg` about a random axis (per seed).
Errors: after the rigid (no scale) alignment of the estimated camera centres onto the true ones;
the true error is also taken when the convergence test fires (`pos_at_converge_m`, the periodic
solve's), with the end solve of a copy of the run then (`pos_stopped_m`: what a run with auto_stop
returns; --no-stop-solve skips it), while the run itself goes on to the end. Runs go seed by seed
across the cases and each row prints as its run ends. The issue's full protocol is
`--duration 180 --seeds 10 --persons 1 2 --large-init` (`--jobs 2` runs two at once in two worker
processes; rows print as runs end, the table and the JSON come in protocol order; the first failure
cancels the runs not yet started; timings — cycle_s, bundle_s, resect_s — compare only at the same
--jobs on equally free cores); the default is shorter to fit a shared 2-core machine. Note the
floor the protocol sets: the scale is the one that best matches the perturbed guess
(refine.match_initial_scale), which alone costs ≈ 0.024 m (0.25 m guesses) and ≈ 0.048 m (0.50 m
guesses) of mean position error over seeds 0–9, with the shape exact. The cameras a run reports
unconstrained (engine.unconstrained(): with 1 person some never see it at the filter's confidence and
keep their guess, and some the end solve sees too little to take keep the online estimate) count in
pos_err_m / rot_err_deg; `pos_calibrated_m` / `rot_calibrated_deg` are the
errors of the others alone, aligned among themselves.
The run ends with the bundle adjustment over the archived hypotheses (engine.finish()): the rows give
the online estimate's error just before it (`pos_online_m`, `rot_online_deg`) and the end solve's
wall time (`bundle_s`, not part of `cycle_s`).

Shelf (`--shelf`): the real OpenPose detections (edge_client.sources.shelf + BottomUpPerception,
the live path) with the official calibration perturbed by `--init-m` / `--init-deg` (all cameras
but the first); frames 300–450 are replayed SHELF_PASSES times, then the median keypoint
reprojection error on frames 451–600 with the official calibration and with ours (same
associations for both), and our pose error against the official one.

Last line JSON: {"sim": {pos_err_m, rot_err_deg, converge_s, cycle_s, … and *_std over seeds},
"sim_large_init": {pos_err_m, rot_err_deg, …}, "shelf": {reproj_px_official, reproj_px_ours,
pos_err_m, rot_err_deg, …}, "cases": every case, "seeds": [...]}.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from server.calibration.lie import so3_exp
from smartedge.bench.report import print_summary, print_table

if TYPE_CHECKING:  # the simulator and GTSAM load when a benchmark runs, not for `smartedge --help`
    from api.camera import CameraModel
    from edge_client.perception.topdown import TopDownPerception
    from edge_client.sim import World
    from server.fusion.types import Frameset

RATE_HZ = 15.0


def _at_least_one(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Calibrate the simulated 20-camera lab (and with --shelf the real Shelf recording) "
                          "from perturbed camera poses; prints one row per run, a table, then a JSON line.")
    parser.epilog = ("The full protocol: smartedge bench calib --duration 180 --seeds 10 --persons 1 2 "
                     "--large-init --shelf --jobs 2 (about 2.5 hours on 2 free cores).")
    parser.add_argument("--data", default=None, help="folder holding bonn_lab/ and shelf/ (default ../shared/data)")
    parser.add_argument("--duration", type=float, default=60.0,
                        help="seconds of walking per run (default 60; the full protocol: 180)")
    parser.add_argument("--seeds", type=_at_least_one, default=1,
                        help="seeds per scenario (default 1; the full protocol: 10)")
    parser.add_argument("--persons", type=int, nargs="+", default=[2],
                        help="person counts (default 2; the full protocol: 1 2)")
    parser.add_argument("--init-m", type=float, default=0.25, metavar="M",
                        help="the guess's position error per camera, m (default 0.25)")
    parser.add_argument("--init-deg", type=float, default=10.0, metavar="DEG",
                        help="the guess's rotation error per camera, degrees (default 10)")
    parser.add_argument("--large-init", action="store_true", help="also run 0.50 m / 20° (2 persons)")
    parser.add_argument("--sweep", action="store_true",
                        help="also the paper's init-error sweep 0.10/5, 0.35/15, 0.75/20 (2 persons)")
    parser.add_argument("--seed-start", type=int, default=0, help="first seed (split seeds across machines)")
    parser.add_argument("--reference", choices=("first", "auto"), default="first",
                        help="first: the first camera (cam_0, Shelf's 0) fixed and left unperturbed; auto: "
                             "every camera perturbed, the engine's choice (the camera in most hypotheses) fixed")
    parser.add_argument("--rate", type=float, default=RATE_HZ, help="frameset rate, Hz")
    parser.add_argument("--trace", default=None,
                        help="write per-cycle [t_s, max σ m, max σ deg, mean pos err m, mean rot err deg, "
                             "max pos err m] and per periodic solve [t_s, max step from the previous solve m, "
                             "deg, max σ m, deg, cameras solved, mean pos err m, mean rot err deg, max pos err m, "
                             "wall s] of every run to this JSON file (to validate the convergence test)")
    parser.add_argument("--no-stop-solve", action="store_true",
                        help="skip the end solve at convergence (pos_stopped_m: what an auto-stopped run returns)")
    parser.add_argument("--shelf", action="store_true", help="also the real Shelf scenario (data/shelf/)")
    parser.add_argument("--shelf-passes", type=int, default=SHELF_PASSES,
                        help="replays of Shelf frames 300-450 (each 6 s of capture time, 12 cycles)")
    parser.add_argument("--no-sim", action="store_true", help="skip the simulated lab (with --shelf)")
    parser.add_argument("--jobs", type=_at_least_one, default=1,
                        help="runs at once, in that many worker processes (e.g. 2 on 2 free cores)")


def perturb(T_true: Mapping[str, NDArray[np.float64]], reference: str | None, pos_m: float, rot_deg: float,
            rng: np.random.Generator) -> dict[str, NDArray[np.float64]]:
    """Every pose but the reference (None: every pose) moved pos_m in a random direction and rotated
    rot_deg about a random axis."""
    out = {}
    for sid, T in T_true.items():
        Tp = np.array(T, dtype=np.float64, copy=True)
        if sid != reference:
            d, a = rng.normal(size=3), rng.normal(size=3)
            Tp[:3, 3] += pos_m * d / np.linalg.norm(d)
            Tp[:3, :3] = so3_exp(np.radians(rot_deg) * a / np.linalg.norm(a)) @ Tp[:3, :3]
        out[sid] = Tp
    return out


def calibrated_errors(T_est: NDArray[np.float64], T_true: NDArray[np.float64], camera_ids: Sequence[str],
                      unconstrained: Mapping[str, str]) -> tuple[float, float]:
    """Mean position (m) and orientation (deg) error of the cameras a run calibrated — those not in
    engine.unconstrained() (camera id -> reason), what CalibrationRun.result_extrinsics returns — after
    the rigid alignment of those cameras alone, so the others' poses do not move it; T_est, T_true
    (C, 4, 4). NaN with fewer than 3 such cameras."""
    from server.calibration.refine import rigid_alignment_errors

    keep = np.array([sid not in unconstrained for sid in camera_ids], dtype=bool)
    if keep.sum() < 3:
        return float("nan"), float("nan")
    pos, rot = rigid_alignment_errors(T_est[keep], T_true[keep])
    return float(pos.mean()), float(rot.mean())


def sim_frameset(world: World, perception: TopDownPerception, camera_ids: Sequence[str], frame: int,
                 rate_hz: float) -> Frameset:
    """One frameset of every camera's simulated percepts at frame / rate_hz."""
    from api.messages import Percepts
    from edge_client.sources.base import SourceFrame
    from server.fusion.types import Frameset, View

    t = frame / rate_hz
    views = {}
    for sid in camera_ids:
        obs = world.observe(sid, t, frame)
        persons = perception.perceive(SourceFrame(frame_index=frame, capture_time_s=t, payload=obs.candidates), None)
        # The true person id as the track id: only to count mixed hypotheses (association ignores it).
        persons = [p.model_copy(update={"local_track_id": int(i)})
                   for p, i in zip(persons, obs.candidate_person_ids, strict=True)]
        views[sid] = View(sid, Percepts(frame_index=frame, capture_time_s=t, persons=persons), t)
    return Frameset(frame, t, views)


def run_case(n_persons: int, seed: int, duration_s: float, pos_m: float, rot_deg: float, rate_hz: float,
             data_dir: Path | None, reference: str = "first", stop_solve: bool = True) -> dict[str, float]:
    """One simulated run (auto_stop off: it runs the whole duration, and the convergence test's time
    and the true error then are recorded; with stop_solve, also the end solve of a copy of the engine
    at convergence, what an auto-stopped run would return)."""
    from edge_client.perception.topdown import TopDownPerception
    from edge_client.sim import World
    from server.calibration.config import CalibrationSettings
    from server.calibration.refine import rigid_alignment_errors
    from server.calibration.run import CalibrationRun

    world = World("lab", n_persons, seed, data_dir=data_dir)
    ids = sorted(world.cameras)
    T_true = {sid: world.cameras[sid].T_world_camera for sid in ids}
    fixed = ids[0] if reference == "first" else None
    T0 = perturb(T_true, fixed, pos_m, rot_deg, np.random.default_rng([seed, 0xCA1]))
    run = CalibrationRun(0, {sid: world.cameras[sid].model for sid in ids}, T0,
                         CalibrationSettings(seed=seed), reference_camera=fixed)
    perception = TopDownPerception()
    truth = np.stack([T_true[s] for s in run.engine.camera_ids])
    p0, r0 = rigid_alignment_errors(run.engine.T_world_camera, truth)
    t0 = time.perf_counter()
    e = run.engine
    at_converge: tuple[float, float] = (float("nan"), float("nan"))
    stopped: tuple[float, float] = (float("nan"), float("nan"))
    trace: list[list[float]] = []
    solves: list[list[float]] = []
    for f in range(int(duration_s * rate_hz)):
        n_bundles = len(e.bundles)
        stats = run.process(sim_frameset(world, perception, ids, f, rate_hz))
        if stats is not None:  # the convergence test's inputs beside the true error, per cycle
            sig_m, sig_deg = e.sigma()
            pc, rc = rigid_alignment_errors(e.T_world_camera, truth)
            trace.append([stats.time_s, float(sig_m.max()), float(sig_deg.max()), float(pc.mean()),
                          float(rc.mean()), float(pc.max())])
        if len(e.bundles) > n_bundles:  # a periodic solve: what the convergence test compared
            b = e.bundles[-1]
            sig_m, sig_deg = e.sigma()
            pc, rc = rigid_alignment_errors(e.T_world_camera, truth)
            solves.append([b.time_s, b.since_previous_m, b.since_previous_deg, float(sig_m.max()),
                           float(sig_deg.max()), float(b.solved), float(pc.mean()), float(rc.mean()),
                           float(pc.max()), b.wall_s])
        if e.converged_at_s is not None and not np.isfinite(at_converge[0]):
            pc, rc = rigid_alignment_errors(e.T_world_camera, truth)  # validates the convergence test
            at_converge = (float(pc.mean()), float(rc.mean()))
            if stop_solve:  # what a run with auto_stop returns: the end solve at convergence
                stopped_engine = copy.deepcopy(e)
                stopped_engine.finish()
                ps, rs = rigid_alignment_errors(stopped_engine.T_world_camera, truth)
                stopped = (float(ps.mean()), float(rs.mean()))
    pos_online, rot_online = rigid_alignment_errors(e.T_world_camera, truth)
    run.finish()  # the final bundle adjustment
    pos, rot = rigid_alignment_errors(e.T_world_camera, truth)
    unconstrained = e.unconstrained()
    pos_cal, rot_cal = calibrated_errors(e.T_world_camera, truth, e.camera_ids, unconstrained)
    walls = [c.wall_s for c in e.cycles]
    final = [b for b in e.bundles if b.final]
    return {"pos_err_m": float(pos.mean()), "rot_err_deg": float(rot.mean()), "pos_max_m": float(pos.max()),
            # the same over the cameras the run calibrated, aligned without the unconstrained ones
            "pos_calibrated_m": pos_cal, "rot_calibrated_deg": rot_cal,
            "pos_online_m": float(pos_online.mean()), "rot_online_deg": float(rot_online.mean()),
            # the end solve's rounds (twice as many when the resection after them moved a camera)
            "bundle_s": float(sum(b.wall_s for b in final)) if final else float("nan"),
            "bundle_dropped": float(final[-1].views_dropped) if final else float("nan"),
            # actual / claimed keypoint σ of the end solve (√ of its variance of unit weight)
            "sigma0": final[-1].sigma0 if final else float("nan"),
            "init_pos_m": float(p0.mean()), "init_rot_deg": float(r0.mean()),
            "converge_s": float(e.converged_at_s) if e.converged_at_s is not None else float("nan"),
            "pos_at_converge_m": at_converge[0], "rot_at_converge_deg": at_converge[1],
            "pos_stopped_m": stopped[0], "rot_stopped_deg": stopped[1],
            "mixed_rate": e.mixed_total / max(e.queue.added_total, 1),
            "cycle_s": float(np.mean(walls)) if walls else float("nan"), "cycles": float(len(e.cycles)),
            "unconstrained": float(len(unconstrained)), "wall_s": time.perf_counter() - t0,
            "resections": float(len(e.resections)),
            # per bundle() call that resected (every periodic one after the first, the end solve: its
            # resections before and after its rounds)
            "resect_s": float(np.mean(rs)) if (rs := [b.resect_wall_s for b in e.bundles if b.resect_wall_s > 0])
            else float("nan"),
            "sigma_max_m": float(e.sigma()[0].max()), "sigma_max_deg": float(e.sigma()[1].max()),
            "trace": trace, "solves": solves}  # type: ignore[dict-item]


SHELF_CALIB_FRAMES = (300, 450)  # the issue: calibrate on these (inclusive) ...
SHELF_EVAL_FRAMES = (451, 600)  # ... and report the keypoint reprojection error on these
SHELF_PASSES = 10  # replays of the 151 calibration framesets (6 s at 25 Hz, 12 cycles each); 30 did no better
# Shelf's people stand closer than the reference's 100 px crowd gap in its 1032×776 images: with it,
# 2 of 19 persons of frame 451 pass the filter and the official calibration's held-out hypotheses
# (19 in frames 451–500) reproject at a 50 px median (mostly mixed); with none, 105 at 2.9 px.
SHELF_CROWD_GAP_PX = 0.0
# The calibration run's keypoint confidence threshold on Shelf. OpenPose's torso confidences in the
# reference camera ("0", fixed) sit just under the reference's 0.6 (hips: median 0.54 / 0.59): at 0.6
# only 47 of its 441 persons of frames 300–450 pass and 20 of 283 hypotheses (6 under the run's
# association) include it, so the whole rig's pose relative to it rested on a handful of views — the
# final bundle's marginal σ was ≈ 4° for every other camera, and it landed 4–6° off the official
# calibration while cameras 1–4 agreed with it to 0.3–1.1° among themselves. At 0.5: 188 of 326
# hypotheses include it. The evaluation keeps the reference's 0.6 (the same observations as before), and
# so does the bundle adjustment's projection factors (bundle.BUNDLE_MIN_CONFIDENCE): the keypoints
# between 0.5 and 0.6 serve the association only.
SHELF_MIN_CONFIDENCE = 0.5


def shelf_framesets(data_dir: Path, frames: tuple[int, int]) -> tuple[dict[str, CameraModel], list[Frameset]]:
    """The real Shelf detections of frames[0]..frames[1] as framesets (BottomUpPerception per camera,
    the live path's), and the official calibration's camera models."""
    from api.camera import CameraModel
    from api.messages import Percepts
    from edge_client.perception.bottomup import BottomUpPerception
    from edge_client.sources.base import SourceFrame
    from edge_client.sources.shelf import SHELF_FIRST_FRAME, SHELF_FPS, load_calibration, parse_detections
    from server.fusion.types import Frameset, View

    calib = load_calibration(data_dir / "calibration.json")
    cams = {sid: CameraModel(intr, np.asarray(extr.T_world_camera)) for sid, (intr, extr) in calib.items()}
    perception = BottomUpPerception()
    dets = {sid: parse_detections(data_dir / "detection" / f"{sid}.txt", c.width_px, c.height_px)
            for sid, (c, _) in calib.items()}
    out = []
    for f in range(frames[0], frames[1] + 1):
        t = (f - frames[0]) / SHELF_FPS
        views = {}
        for sid in sorted(cams):
            frame = SourceFrame(frame_index=f, capture_time_s=t, payload=dets[sid][f - SHELF_FIRST_FRAME])
            views[sid] = View(sid, Percepts(frame_index=f, capture_time_s=t,
                                            persons=perception.perceive(frame, None)), t)
        out.append(Frameset(f, t, views))
    return cams, out


def keypoint_reprojection_px(
    cams: Mapping[str, CameraModel], framesets: Sequence[Frameset], T_assoc: NDArray[np.float64],
    T_eval: NDArray[np.float64],
) -> float:
    """Median keypoint reprojection error (px) over held-out framesets: persons associated once with
    T_assoc (C, 4, 4) — the same observations for every calibration compared — then each joint
    triangulated (DLT) and reprojected with T_eval (C, 4, 4). The median: the bottom-up detections'
    limb mix-ups and the remaining mixed hypotheses put a tail of 100+ px errors into the mean
    (60.7 px with the official calibration). Associated under ours instead, both calibrations do worse
    and the official one still wins (Shelf seed 0: 4.170 px official, 4.205 ours, against 3.888 / 3.960):
    associating under the official calibration does not decide the comparison. Nor does the DLT: with
    each joint refined to its least reprojection error (Gauss–Newton from the DLT, seeds 0–1) the
    official calibration scores 3.810 px and ours 3.886 / 3.876 (confidence-weighted), 3.826 against
    3.896 / 3.892 (unweighted), 3.691 against 3.777 / 3.775 (Huber at 10 px), against 3.888 / 3.960 /
    3.958 with the DLT: the same gap."""
    from server.calibration.associate import associate
    from server.calibration.config import CalibrationSettings
    from server.calibration.filter import filter_frameset
    from server.calibration.hypotheses import make_hypotheses
    from server.calibration.landmarks import projection_matrices, reprojection_norm, triangulate
    from server.calibration.optimise import stack_observations

    ids = sorted(cams)
    index = {sid: i for i, sid in enumerate(ids)}
    focal_px = np.array([0.5 * (cams[s].K[0, 0] + cams[s].K[1, 1]) for s in ids])
    settings = CalibrationSettings(crowd_gap_px=SHELF_CROWD_GAP_PX)
    errs = []
    for fs in framesets:
        det = filter_frameset(fs, cams, index, settings)
        if det is None:
            continue
        hyps = make_hypotheses(det, associate(det, T_assoc, settings), T_assoc)
        if not hyps:
            continue
        obs = stack_observations(hyps, len(ids))
        P = projection_matrices(T_eval)
        xyz = triangulate(obs.xn, obs.conf, P)
        err = reprojection_norm(xyz, obs.xn, P) * focal_px[None, :, None]
        used = (obs.conf > 0) & np.isfinite(err)
        errs.append(err[used])
    return float(np.median(np.concatenate(errs))) if errs else float("nan")


def run_shelf(data_dir: Path, seed: int, pos_m: float, rot_deg: float, passes: int = SHELF_PASSES,
              reference: str = "first") -> dict[str, float]:
    """Calibrate on Shelf frames 300–450 from the official calibration perturbed by pos_m / rot_deg
    (reference "first": every camera but the first, which is fixed; "auto": every camera, the
    engine fixing the one in most hypotheses); the reprojection error on frames 451–600 with the
    official calibration and with ours, and our pose error against the official one."""
    from server.calibration.config import CalibrationSettings
    from server.calibration.refine import rigid_alignment_errors
    from server.calibration.run import CalibrationRun
    from server.fusion.types import Frameset

    cams, calib_fs = shelf_framesets(data_dir, SHELF_CALIB_FRAMES)
    _, eval_fs = shelf_framesets(data_dir, SHELF_EVAL_FRAMES)
    ids = sorted(cams)
    T_off = {sid: cams[sid].T_world_camera for sid in ids}
    fixed = ids[0] if reference == "first" else None
    T0 = perturb(T_off, fixed, pos_m, rot_deg, np.random.default_rng([seed, 0x5E1F]))
    settings = CalibrationSettings(seed=seed, crowd_gap_px=SHELF_CROWD_GAP_PX, min_confidence=SHELF_MIN_CONFIDENCE)
    run = CalibrationRun(0, cams, T0, settings, reference_camera=fixed)
    span_s = calib_fs[-1].capture_time_s + 1.0 / 25.0
    for k in range(passes):  # replay: time keeps increasing across passes
        for fs in calib_fs:
            run.process(Frameset(fs.frameset_id + k * 1000, fs.capture_time_s + k * span_s, fs.views))
    run.finish()
    e = run.engine
    official = np.stack([T_off[s] for s in e.camera_ids])
    pos, rot = rigid_alignment_errors(e.T_world_camera, official)
    p0, r0 = rigid_alignment_errors(np.stack([T0[s] for s in e.camera_ids]), official)
    return {"reproj_px_official": keypoint_reprojection_px(cams, eval_fs, official, official),
            "reproj_px_ours": keypoint_reprojection_px(cams, eval_fs, official, e.T_world_camera),
            "reproj_px_initial": keypoint_reprojection_px(cams, eval_fs, official,
                                                          np.stack([T0[s] for s in e.camera_ids])),
            "pos_err_m": float(pos.mean()), "rot_err_deg": float(rot.mean()),
            "init_pos_m": float(p0.mean()), "init_rot_deg": float(r0.mean()), "cycles": float(len(e.cycles))}


def _mean(rows: list[dict[str, float]], key: str) -> float | None:
    """Mean over the runs where the figure exists (None if none: e.g. never converged)."""
    vals = [r[key] for r in rows if np.isfinite(r[key])]
    return round(float(np.mean(vals)), 4) if vals else None


def _std(rows: list[dict[str, float]], key: str) -> float | None:
    """Spread (population std) over the runs where the figure exists."""
    vals = [r[key] for r in rows if np.isfinite(r[key])]
    return round(float(np.std(vals)), 4) if vals else None


def _stats(rows: list[dict[str, float]], keys: Sequence[str]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k in keys:
        out[k], out[f"{k}_std"] = _mean(rows, k), _std(rows, k)
    return out


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None else format(value, spec)


def _shelf_row(seed: int, r: Mapping[str, float]) -> tuple[str, str]:
    return (f"  shelf seed {seed}",
            f"reproj {r['reproj_px_ours']:.2f} px ours vs {r['reproj_px_official']:.2f} official "
            f"({r['reproj_px_initial']:.2f} initial), pos {r['pos_err_m']:.3f} m / rot "
            f"{r['rot_err_deg']:.2f}° vs official (from {r['init_pos_m']:.3f} / {r['init_rot_deg']:.2f})")


def _case_row(key: tuple[int, float, float], seed: int, r: Mapping) -> tuple[str, str]:
    n, pm, rd = key
    return (f"  seed {seed}: {n} p, {pm:.2f} m / {rd:.0f}°",
            f"pos {r['pos_err_m']:.3f} m (max {r['pos_max_m']:.3f}), rot {r['rot_err_deg']:.2f}° "
            f"({r['unconstrained']:.0f} unconstrained, the others {r['pos_calibrated_m']:.3f} m / "
            f"{r['rot_calibrated_deg']:.2f}°; online {r['pos_online_m']:.3f} m / {r['rot_online_deg']:.2f}°, "
            f"final bundle "
            f"{r['bundle_s']:.1f} s, {r['bundle_dropped']:.0f} views dropped, keypoint σ "
            f"actual/claimed {r['sigma0']:.2f}), "
            f"converged {r['converge_s']:.1f} s at {r['pos_at_converge_m']:.3f} m (stopped there: "
            f"{r['pos_stopped_m']:.3f} m / {r['rot_stopped_deg']:.2f}°), "
            f"mixed {100 * r['mixed_rate']:.1f} %, {r['resections']:.0f} resections "
            f"({r['resect_s']:.1f} s per solve), "
            f"cycle {r['cycle_s']:.3f} s, final max σ "
            f"{r['sigma_max_m']:.3f} m / {r['sigma_max_deg']:.2f}°; solves (t: step from the previous, "
            f"σ) " + ", ".join(f"{v[0]:.0f} s: {v[1]:.3f} m {v[2]:.2f}° σ {v[3]:.3f} m {v[4]:.2f}°"
                               for v in r["solves"][1:]))


def main(args: argparse.Namespace) -> int:
    if args.no_sim and not args.shelf:
        raise SystemExit("smartedge bench calib: --no-sim leaves nothing to run without --shelf")
    data = Path(args.data) if args.data else None
    cases = [(n, args.init_m, args.init_deg) for n in args.persons]
    if args.large_init:
        cases.append((2, 0.50, 20.0))
    if args.sweep:
        cases += [(2, 0.10, 5.0), (2, 0.35, 15.0), (2, 0.75, 20.0)]
    seeds = range(args.seed_start, args.seed_start + args.seeds)
    keys = list(dict.fromkeys([] if args.no_sim else cases))  # a case named twice runs once
    # Seed by seed across the cases, each row printed as its run ends: a protocol cut short by a
    # deadline still has every case's first seeds. Shelf's seeds go first.
    jobs: list[tuple[tuple[int, float, float] | None, int]] = [(None, s) for s in (seeds if args.shelf else [])]
    jobs += [(key, s) for s in ([] if args.no_sim else seeds) for key in keys]
    shelf_dir = None
    if args.shelf:
        from edge_client.sim.scenes import default_data_dir
        shelf_dir = (data or default_data_dir()) / "shelf"
    by_job: dict[tuple[tuple[int, float, float] | None, int], dict] = {}
    row_of: dict[tuple[tuple[int, float, float] | None, int], tuple[str, str]] = {}

    def record(job: tuple[tuple[int, float, float] | None, int], r: dict) -> None:
        by_job[job] = r
        key, seed = job
        row_of[job] = _shelf_row(seed, r) if key is None else _case_row(key, seed, r)
        print(*row_of[job], flush=True)
        if args.trace and key is not None:  # rewritten after every run, like the rows
            Path(args.trace).write_text(json.dumps({
                f"{k[0]}p_{k[1]:.2f}m_{k[2]:.0f}deg_seed{s}": {"cycles": by_job[(k, s)]["trace"],
                                                              "solves": by_job[(k, s)]["solves"]}
                for k, s in jobs if k is not None and (k, s) in by_job}))

    def call_of(job: tuple[tuple[int, float, float] | None, int]) -> tuple[Callable[..., dict], tuple]:
        key, seed = job
        if key is None:
            return run_shelf, (shelf_dir, seed, args.init_m, args.init_deg, args.shelf_passes, args.reference)
        n, pm, rd = key
        return run_case, (n, seed, args.duration, pm, rd, args.rate, data, args.reference, not args.no_stop_solve)

    if args.jobs <= 1:
        for job in jobs:
            fn, fn_args = call_of(job)
            record(job, fn(*fn_args))
    else:
        # Runs are independent: handed out in protocol order to worker processes (spawned, so GTSAM,
        # numba and the simulator start clean in each), their rows printed as they end. A failure or
        # Ctrl-C cancels what has not started instead of running the rest of the protocol unseen.
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(fn, *fn_args): job for job in jobs for fn, fn_args in [call_of(job)]}
            try:
                for fut in as_completed(futures):
                    record(futures[fut], fut.result())
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    rows = [row_of[job] for job in jobs]  # the table in protocol order, whatever order the runs ended
    shelf = [by_job[(None, s)] for s in seeds if (None, s) in by_job]
    results = {key: [by_job[(key, s)] for s in seeds] for key in keys}
    for (n, pm, rd), rs in results.items():
        rows.append((f"{n} person(s), init {pm:.2f} m / {rd:.0f}°",
                     f"pos {_fmt(_mean(rs, 'pos_err_m'), '.3f')} ± {_fmt(_std(rs, 'pos_err_m'), '.3f')} m "
                     f"(from {_fmt(_mean(rs, 'init_pos_m'), '.3f')}), "
                     f"rot {_fmt(_mean(rs, 'rot_err_deg'), '.2f')} ± {_fmt(_std(rs, 'rot_err_deg'), '.2f')}° "
                     f"(from {_fmt(_mean(rs, 'init_rot_deg'), '.2f')}), "
                     f"the calibrated cameras alone {_fmt(_mean(rs, 'pos_calibrated_m'), '.3f')} m / "
                     f"{_fmt(_mean(rs, 'rot_calibrated_deg'), '.2f')}°, "
                     f"converged {_fmt(_mean(rs, 'converge_s'), '.1f')} s "
                     f"({sum(np.isfinite(r['converge_s']) for r in rs)}/{len(rs)}, at "
                     f"{_fmt(_mean(rs, 'pos_at_converge_m'), '.3f')} m, stopped there "
                     f"{_fmt(_mean(rs, 'pos_stopped_m'), '.3f')} m), "
                     f"mixed {_fmt(_mean(rs, 'mixed_rate'), '.3f')}, "
                     f"cycle {_fmt(_mean(rs, 'cycle_s'), '.3f')} s, "
                     f"{_fmt(_mean(rs, 'cycles'), '.0f')} cycles, "
                     f"{_fmt(_mean(rs, 'unconstrained'), '.1f')} unconstrained"))
    print_table(rows, f"calibration, Shelf × seeds {list(seeds)}, reference {args.reference} (paper: 4.01 px ours vs "
                      "4.57 px its checkerboard reference)" if args.no_sim else
                      f"calibration, simulated 20-camera lab, {args.duration:.0f} s × seeds {list(seeds)}, "
                      f"reference {args.reference} "
                      "(paper: 0.052 m / 0.44° at 0.25 m / 10°, 2 persons)")
    main_rs = results.get((2, args.init_m, args.init_deg)) or next(iter(results.values()), [])
    large = results.get((2, 0.50, 20.0))
    print_summary({
        "sim": _stats(main_rs, ("pos_err_m", "rot_err_deg", "converge_s", "cycle_s", "pos_at_converge_m",
                                "pos_stopped_m", "rot_stopped_deg", "mixed_rate", "pos_online_m",
                                "rot_online_deg", "bundle_s", "sigma0")),
        "sim_large_init": _stats(large, ("pos_err_m", "rot_err_deg", "converge_s", "pos_at_converge_m",
                                         "pos_stopped_m", "mixed_rate", "pos_online_m",
                                         "rot_online_deg")) if large else None,
        "cases": {f"{n}p_{pm:.2f}m_{rd:.0f}deg": _stats(rs, ("pos_err_m", "rot_err_deg", "pos_calibrated_m",
                                                              "rot_calibrated_deg", "unconstrained", "converge_s",
                                                              "pos_at_converge_m", "rot_at_converge_deg",
                                                              "pos_stopped_m", "rot_stopped_deg",
                                                              "cycle_s", "bundle_s", "mixed_rate",
                                                              "resections", "resect_s"))
                  for (n, pm, rd), rs in results.items()},
        "shelf": _stats(shelf, ("reproj_px_official", "reproj_px_ours", "reproj_px_initial", "pos_err_m",
                                "rot_err_deg")) if shelf else None,
        "duration_s": args.duration, "seeds": list(seeds), "reference": args.reference,
    })
    return 0
