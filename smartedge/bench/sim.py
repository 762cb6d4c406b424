"""`smartedge bench sim`: pose fusion with feedback on the simulated world, against ground truth.

In-process and deterministic: every camera of the simulated room observes the world, its
perception (the same TopDownPerception a sim sensor runs) turns candidates into percepts using the
feedback of the previous frameset, and the backend's FusionPipeline fuses them. The run is made
twice, with and without feedback, on identical observations. Measured: MPJPE of the fused 3D
joints (mm), ID switches, framesets/s of the fusion pipeline alone, and the sensors' 2D keypoint
error against the true projections (px) with and without feedback.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from api.joints import N_COCO
from api.messages import Feedback, Percepts, PersonPercept
from api.rest import SceneState
from edge_client.perception.feedback_fusion import FeedbackSettings
from edge_client.perception.topdown import TopDownPerception, TopDownSettings
from edge_client.sim.world import World
from edge_client.sources.base import SourceFrame
from server.fusion.pipeline import FusionPipeline, FusionSettings
from server.fusion.types import Frameset, View
from smartedge.bench.report import print_summary, print_table

MATCH_GATE_3D_M = 0.5  # a fused person farther than this (mean joint distance) is not that person
MATCH_GATE_2D_PX = 60.0
PCK_FRACTION = 0.1  # a 2D joint is "detected" within 10 % of the person's true box height


@dataclass
class RunStats:
    err3d_m: list[float] = field(default_factory=list)
    gt_persons: int = 0
    matched_persons: int = 0
    id_switches: int = 0
    fusion_s: float = 0.0
    fusion_cpu_s: float = 0.0  # this thread's CPU time: what fusion costs without contention
    framesets: int = 0
    err2d_px: list[float] = field(default_factory=list)
    joints_in_image: int = 0
    joints_within_pck: int = 0
    last_track: dict[int, int] = field(default_factory=dict)


def _match(cost: NDArray[np.float64], gate: float) -> list[tuple[int, int]]:
    if cost.size == 0:
        return []
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
    return [(r, c) for r, c in zip(rows, cols, strict=True) if cost[r, c] <= gate]


def _score_3d(scene: SceneState, gt_xyz: NDArray[np.float64], stats: RunStats) -> None:
    """Hungarian match of fused persons to true persons (COCO-17 joints), MPJPE and ID switches."""
    stats.gt_persons += len(gt_xyz)
    if not scene.persons:
        return
    pred = np.array([[j if j is not None else [np.nan] * 3 for j in p.joints_xyz_m[:N_COCO]]
                     for p in scene.persons], dtype=np.float64)  # (Q, 17, 3)
    d = np.linalg.norm(gt_xyz[:, None, :N_COCO] - pred[None], axis=-1)  # (P, Q, 17)
    with np.errstate(invalid="ignore"):
        cost = np.nanmean(d, axis=-1)
    for gi, qi in _match(cost, MATCH_GATE_3D_M):
        stats.matched_persons += 1
        stats.err3d_m += d[gi, qi][np.isfinite(d[gi, qi])].tolist()
        tid = scene.persons[qi].track_id
        if gi in stats.last_track and stats.last_track[gi] != tid:
            stats.id_switches += 1
        stats.last_track[gi] = tid


def match_percepts_2d(
    persons: list[PersonPercept], gt_uv: NDArray[np.float64], gt_in_image: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[tuple[int, int]]]:
    """A sensor's percepts against the true projections of the persons: per-joint distances d
    (P, N, 17) px, the percepts' valid joints (N, 17), and the (true, percept) pairs matched by mean
    joint distance over ≥ 3 shared joints (Hungarian, MATCH_GATE_2D_PX gate)."""
    uv = np.array([p.uv_px for p in persons], dtype=np.float64).reshape(len(persons), N_COCO, 2)
    valid = np.array([p.confidence for p in persons], dtype=np.float64).reshape(len(persons), N_COCO) > 0
    d = np.linalg.norm(gt_uv[:, None] - uv[None], axis=-1)  # (P, N, 17)
    use = gt_in_image[:, None] & valid[None]
    with np.errstate(invalid="ignore"):
        cost = np.where(use.sum(-1) >= 3, np.nansum(np.where(use, d, 0), -1) / np.maximum(use.sum(-1), 1),
                        np.inf)
    return d, valid, _match(cost, MATCH_GATE_2D_PX)


def _score_2d(persons: list[PersonPercept], gt_uv: NDArray[np.float64], gt_in_image: NDArray[np.bool_],
              stats: RunStats) -> None:
    """2D error of the sensor's percepts against the true projections of the persons it saw."""
    if not persons or len(gt_uv) == 0:
        return
    d, valid, pairs = match_percepts_2d(persons, gt_uv, gt_in_image)
    for gi, ni in pairs:
        inside = gt_in_image[gi]
        box_h = np.ptp(gt_uv[gi, inside, 1]) if inside.sum() >= 2 else 0.0
        ok = inside & valid[ni]
        stats.err2d_px += d[gi, ni][ok].tolist()
        stats.joints_in_image += int(inside.sum())
        stats.joints_within_pck += int((ok & (d[gi, ni] <= PCK_FRACTION * box_h)).sum())


def run(world: World, frames: int, rate_hz: float, feedback: bool) -> RunStats:
    camera_ids = sorted(world.cameras, key=lambda c: int(c.split("_")[-1]))
    cameras = {cid: world.cameras[cid].model for cid in camera_ids}
    fb_settings = FeedbackSettings(enabled=feedback)
    perception = {cid: TopDownPerception(TopDownSettings(feedback=fb_settings)) for cid in camera_ids}
    pipeline = FusionPipeline(FusionSettings(min_hits_to_publish=3, floor_z_m=0.0))
    period_s = 1.0 / rate_hz
    delays = dict.fromkeys(camera_ids, period_s)  # feedback of frameset k is used at frame k + 1
    last_feedback: dict[str, Feedback] = {}
    stats = RunStats()
    for k in range(frames):
        t_s = k * period_s
        views = {}
        for cid in camera_ids:
            obs = world.observe(cid, t_s, k)
            frame = SourceFrame(frame_index=k, capture_time_s=t_s, payload=obs.candidates)
            persons = perception[cid].perceive(frame, last_feedback.get(cid) if feedback else None)
            _score_2d(persons, obs.gt_uv_px, obs.gt_in_image, stats)
            views[cid] = View(cid, Percepts(frame_index=k, capture_time_s=t_s, persons=persons), t_s)
        t0, c0 = time.perf_counter(), time.thread_time()
        out = pipeline.process(Frameset(k, t_s, views), cameras, delays, t_s)
        stats.fusion_s += time.perf_counter() - t0
        stats.fusion_cpu_s += time.thread_time() - c0
        stats.framesets += 1
        last_feedback = out.feedback
        _score_3d(out.scene, world.joints_world_m(t_s), stats)
    return stats


def main(args: argparse.Namespace) -> int:
    world = World(args.scene, args.persons, args.seed, n_cameras=args.cameras)
    results = {}
    for feedback in (False, True):
        results[feedback] = run(world, args.frames, 30.0, feedback)
    on, off = results[True], results[False]

    def mm(s: RunStats) -> float:
        return round(1e3 * float(np.mean(s.err3d_m)), 1) if s.err3d_m else float("nan")

    def px(s: RunStats) -> float:
        return round(float(np.mean(s.err2d_px)), 2) if s.err2d_px else float("nan")

    def jdr(s: RunStats) -> float:
        return round(100.0 * s.joints_within_pck / max(1, s.joints_in_image), 1)

    fps = on.framesets / on.fusion_s if on.fusion_s else 0.0
    fps_cpu = on.framesets / on.fusion_cpu_s if on.fusion_cpu_s else 0.0
    print_table([
        ("scene", f"{args.scene}, {len(world.cameras)} cameras, {args.persons} persons, "
                  f"{args.frames} frames"),
        ("MPJPE mm (feedback / none)", f"{mm(on)} / {mm(off)}"),
        ("persons matched %", f"{100 * on.matched_persons / max(1, on.gt_persons):.1f} / "
                              f"{100 * off.matched_persons / max(1, off.gt_persons):.1f}"),
        ("ID switches", f"{on.id_switches} / {off.id_switches}"),
        ("framesets/s (fusion only)", f"{fps:.1f} wall (target ≥ 30; {1e3 / max(fps, 1e-9):.1f} ms each); "
                                      f"{fps_cpu:.1f} by CPU time (without contention)"),
        ("2D keypoint error px", f"{px(on)} with feedback / {px(off)} without"),
        ("2D joints detected % (PCK 0.1)", f"{jdr(on)} with feedback / {jdr(off)} without"),
    ], "smartedge bench sim")
    print_summary({
        "mpjpe_mm": mm(on), "mpjpe_mm_no_feedback": mm(off), "id_switches": on.id_switches,
        "framesets_per_s": round(fps, 1), "framesets_per_cpu_s": round(fps_cpu, 1),
        "kp2d_err_px": {"no_feedback": px(off), "feedback": px(on)},
        "kp2d_detected_pct": {"no_feedback": jdr(off), "feedback": jdr(on)},
        "cameras": len(world.cameras), "persons": args.persons, "frames": args.frames,
    })
    return 0
