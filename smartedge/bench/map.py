"""`smartedge bench map`: the semantic voxel map on the simulated, furnished lab, against truth.

1. Throughput on this machine: endpoint integration (points/s: hash, occupancy ring, log-space
   class fusion) and ray traversal (rays/s: 3D DDA over the real lab rays), on clouds rendered
   from the lab's RGB-D cameras.
2. Accuracy: the RGB-D cameras (cam_0–cam_3, as in the real lab) send semantic clouds at 1 Hz
   (simulated depth, segmentation and furniture boxes, through the real edge stage and the
   12 B/point message); the map is compared with the true geometry voxelised from noise-free
   renders of the same cameras (what they can see): occupancy IoU, per-class IoU, mIoU.
3. Carving: a chair is carried away at 20 s; seconds until 90 % of its old voxels that some depth
   camera can observe (the voxel centre in its image and range, no wall or furniture in between,
   from the truth geometry after the move) are not occupied (`carve_s`); the same over the voxels
   the map's free-space rays crossed at least once (`carve_crossed_s`) and over all (`carve_all_s`).
   With the ring of 16 readings an occupied voxel needs 10 free readings to flip: ≥ 10 s at 1 Hz
   for a voxel one camera sees.
4. Occlusion feedback: 2D error (px) of the sensors' output keypoints against the true projections
   on the lab with furniture, without feedback, with feedback, and with feedback + occlusion flags
   from the map (same world, seeds and frames), overall, for visible joints, for joints behind
   furniture, and per joint class. The detector hallucinates occluded joints at moderate
   confidence (furniture.HALLUCINATING_DETECTOR: 0.30-0.60, 10 % missing, 3× σ), as real
   top-down models do; `--detector sim-default` (or `both`, the default) also runs observe's
   default model, under which the 0.30 threshold already drops nearly all occluded joints. The
   flags' precision / recall against the sim's furniture occlusion are measured on the true joints.
   `--occlusion-gate` sets the sensors' agreement gate (FeedbackSettings.occlusion_gate_chi2; default
   0: every flagged joint takes the feedback). The runs repeat over `--seeds` seeds (people, their paths and the
   detector noise differ; the furniture and the map do not): the overall figure is the mean of the
   per-seed means, shown with the per-seed values; the other breakdowns pool the seeds' joints.
Last line JSON: points_per_s, rays_per_s, miou, occupancy_iou, carve_s, reproj_px (the hallucinating
detector's overall means, mean over the seeds; reproj_px_seeds per seed), with details beside them.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from api.codec import encode
from api.joints import N_COCO
from api.messages import Encoding, Feedback, Percepts, PersonPercept
from api.semantics import INDOOR_CLASSES, N_CLASSES, PERSON
from edge_client.perception.feedback_fusion import JOINT_CONF_THRESHOLD, FeedbackSettings
from edge_client.perception.topdown import TopDownPerception, TopDownSettings
from edge_client.sim.depth import DepthNoise, SimRGBD, render_depth
from edge_client.sim.furniture import HALLUCINATING_DETECTOR, LAB_CHAIR_MOVE, FurnishedLab
from edge_client.sim.observe import NoiseModel, box_occlusion
from edge_client.sources.base import SourceFrame
from server.fusion.pipeline import FusionPipeline, FusionSettings
from server.fusion.types import Frameset, View
from server.mapping.keys import KeyTable
from server.mapping.prior import floor_map_voxels, load_floor_map
from server.mapping.raytrace import carve_rows, carve_rows_serial, use_threads
from server.mapping.service import cloud_points
from server.mapping.voxels import SemanticVoxelMap
from smartedge.bench.report import print_summary, print_table
from smartedge.bench.sim import match_percepts_2d

DEPTH_CAMERAS = ("cam_0", "cam_1", "cam_2", "cam_3")
CARVED_SHARE = 0.9


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=50.0,
                   help="simulated seconds of 1 Hz clouds (the chair moves at 20 s; 10 free readings flip a voxel)")
    p.add_argument("--persons", type=int, default=4)
    p.add_argument("--seed", type=int, default=0, help="seed of the map world and the first reprojection seed")
    p.add_argument("--seeds", type=int, default=3,
                   help="reprojection runs over seeds seed … seed+seeds−1 (people and detector noise differ, "
                        "the furniture does not); reproj_px is the mean of the per-seed means")
    p.add_argument("--occlusion-gate", type=float, default=FeedbackSettings().occlusion_gate_chi2,
                   help="χ²₂ gate below which a flagged joint's own detection agrees with the feedback and keeps "
                        "the normal fusion (FeedbackSettings.occlusion_gate_chi2; 0: every flag takes the feedback)")
    p.add_argument("--skip-throughput", action="store_true",
                   help="skip the points/s and rays/s measurements (for iterating on the reprojection part)")
    p.add_argument("--frames", type=int, default=90, help="30 Hz framesets per reprojection run")
    p.add_argument("--pose-cameras", type=int, default=8, help="lab cameras in the reprojection runs")
    p.add_argument("--detector", choices=("hallucinating", "sim-default", "both"), default="both",
                   help="simulated detector of the reprojection runs: occluded joints hallucinated at "
                        "0.30-0.60 confidence (furniture.HALLUCINATING_DETECTOR, the reported reproj_px), "
                        "observe.NoiseModel's default (0.05-0.35), or both")


def _clouds(world: FurnishedLab, t_s: float, k: int) -> list[tuple[NDArray[np.float64], NDArray[np.float64],
                                                                   NDArray[np.float64]]]:
    """Per depth camera: sensor origin (3,), world points (N, 3), class log-probabilities (N, C),
    through the edge stage and the wire format."""
    out = []
    for cid in DEPTH_CAMERAS:
        T = world.cameras[cid].T_world_camera
        xyz, lp = [], []
        for msg in SimRGBD(world, cid).clouds(SourceFrame(k, t_s, None, extra={"sim_time_s": t_s})):
            x, p = cloud_points(msg)
            xyz.append(x @ T[:3, :3].T + T[:3, 3])
            lp.append(p)
        out.append((T[:3, 3], np.concatenate(xyz), np.concatenate(lp)))
    return out


def _truth(world: FurnishedLab, vmap: SemanticVoxelMap, t_s: float) -> dict[int, int]:
    """True voxel → class of what the depth cameras can see at t_s (noise-free, people removed)."""
    boxes, classes = world.static_boxes_at(t_s)
    clean = DepthNoise(sigma_a_m=0.0, sigma_b_per_m=0.0, missing_p=0.0, label_flip_p=0.0, stride_px=2)
    keys, cls = [], []
    for cid in DEPTH_CAMERAS:
        cam = world.cameras[cid]
        f = render_depth(cam, boxes, classes, np.zeros((0, 3)), world.scene.height_m, 0, 0, clean)
        ok = (f.depth_m > 0) & (f.true_class >= 0) & (f.true_class != PERSON)
        xyz = f.rays_z1[ok] * f.depth_m[ok, None]
        keys.append(vmap.keys_of(xyz @ cam.T_world_camera[:3, :3].T + cam.T_world_camera[:3, 3]))
        cls.append(f.true_class[ok].astype(np.int64))
    k, c = np.concatenate(keys), np.concatenate(cls)
    # A voxel's true class: the class of most of its surface samples.
    pair, counts = np.unique(np.stack([k, c], 1), axis=0, return_counts=True)
    order = np.lexsort((-counts, pair[:, 0]))
    pair = pair[order]
    first = np.concatenate([[True], pair[1:, 0] != pair[:-1, 0]])
    return dict(zip(pair[first, 0].tolist(), pair[first, 1].tolist(), strict=True))


def _ious(vmap: SemanticVoxelMap, truth: dict[int, int]) -> tuple[float, dict[str, float]]:
    # Prior walls the cameras never observed are not part of what they can be scored on.
    n = vmap.n_voxels
    occ = vmap.occupied() & ((vmap.seen[:n] != 0) | ~vmap.prior[:n])
    m_keys = vmap.keys()[occ]
    m_cls = vmap.class_ids()[occ]
    t_keys = np.fromiter(truth.keys(), np.int64, len(truth))
    t_cls = np.fromiter(truth.values(), np.int64, len(truth))
    inter = np.intersect1d(m_keys, t_keys).size
    occ_iou = inter / max(1, np.union1d(m_keys, t_keys).size)
    per_class = {}
    for c in np.unique(t_cls):
        a, b = m_keys[m_cls == c], t_keys[t_cls == c]
        per_class[INDOOR_CLASSES[c]] = np.intersect1d(a, b).size / max(1, np.union1d(a, b).size)
    return occ_iou, per_class


@dataclass(frozen=True)
class Throughput:
    points_per_s: float  # endpoint integration (no carving)
    rays_per_s: float  # the map's carving kernel as the map runs it for one cloud (threads or not)
    rays_per_s_threads: float  # the same kernel on numba's threads, every ray traced, same run
    rays_per_s_one_thread: float  # the same kernel on one thread
    rays_per_s_serial: float  # the single-threaded reference kernel (tests' oracle), same rays
    rays_per_cpu_s: float  # per CPU second of this process: the kernel (summed over its threads),
    rays_per_cpu_s_one_thread: float  # … on one thread,
    rays_per_cpu_s_serial: float  # … the reference
    points_per_s_with_carving: float  # integrate(): endpoints + one carving ray per measured voxel
    rays_per_point: float  # carving rays traced per point by integrate()


def _throughput(world: FurnishedLab) -> Throughput:
    clouds = _clouds(world, 1.0, 0) * 8
    vmap = SemanticVoxelMap()
    origins = np.concatenate([np.broadcast_to(o, x.shape) for o, x, _ in clouds])
    xyz = np.concatenate([x for _, x, _ in clouds])
    lp = np.concatenate([p for _, _, p in clouds])
    vmap.integrate(origins[0], xyz[:100], lp[:100])  # compile
    t0 = time.perf_counter()
    for o, x, p in clouds:
        vmap.integrate(o, x, p, carve=False)
    pts_s = len(xyz) / (time.perf_counter() - t0)
    # Carving rays: DDA from the sensor to each point with a hash lookup per voxel passed (each call
    # builds the presence grid from the table, which the map instead keeps between scans). The
    # kernels alternate, so a noisy (shared) machine slows all alike; the best of 3 rounds each.
    def threads(*a: object) -> object:
        return carve_rows(*a, parallel=True)  # type: ignore[arg-type]

    def one_thread(*a: object) -> object:
        return carve_rows(*a, parallel=False)  # type: ignore[arg-type]

    # The map calls carve_rows with parallel=None: at one cloud a call (these sizes) that is one thread.
    kernels = {"parallel": threads, "one_thread": one_thread, "reference": carve_rows_serial}
    ones = np.ones(len(xyz))
    best = dict.fromkeys(kernels, 0.0)
    best_cpu = dict.fromkeys(kernels, 0.0)
    scan = -10
    for kernel in kernels.values():
        kernel(vmap.index.table, vmap.index.row_keys, vmap.grid_m(origins[0]), vmap.grid_m(xyz[:10]), ones[:10],
               vmap.voxel_m, vmap.stamp, -5)
    for _ in range(3):
        for name, kernel in kernels.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for o, x, _ in clouds:
                scan -= 1
                kernel(vmap.index.table, vmap.index.row_keys, vmap.grid_m(o), vmap.grid_m(x), ones[: len(x)],
                       vmap.voxel_m, vmap.stamp, scan)
            best[name] = max(best[name], len(xyz) / (time.perf_counter() - t0))
            best_cpu[name] = max(best_cpu[name], len(xyz) / max(time.process_time() - c0, 1e-9))
    n_rays = sum(len(vmap.carving_rays(o, x)[0]) for o, x, _ in clouds)
    t0 = time.perf_counter()
    for o, x, p in clouds:
        vmap.integrate(o, x, p)
    full_s = len(xyz) / (time.perf_counter() - t0)
    as_map = "parallel" if use_threads(max(len(x) for _, x, _ in clouds), None) else "one_thread"
    return Throughput(pts_s, best[as_map], best["parallel"], best["one_thread"], best["reference"],
                      best_cpu["parallel"], best_cpu["one_thread"], best_cpu["reference"], full_s, n_rays / len(xyz))


def _visible(world: FurnishedLab, centers_m: NDArray[np.float64], t_s: float) -> NDArray[np.bool_]:
    """Voxel centres (N, 3) some depth camera sees at t_s: in its image, within its depth range, and
    no static box (walls, furniture where it stands at t_s) between them and the camera -> (N,)."""
    from edge_client.sim.scenes import project_in_image  # noqa: PLC0415

    noise = DepthNoise()
    boxes = world.static_boxes_at(t_s)[0]
    out = np.zeros(len(centers_m), bool)
    for cid in DEPTH_CAMERAS:
        model = world.cameras[cid].model
        _, z, inside = project_in_image(model, centers_m[None])
        ok = inside[0] & (z[0] > noise.min_range_m) & (z[0] < noise.max_range_m)
        out |= ok & ~box_occlusion(model.center_world_m, centers_m, boxes)
    return out


@dataclass(frozen=True)
class Carving:
    """The moved chair's old voxels (occupied when it moved) and how they were carved.

    observable: the voxel's centre is seen by some depth camera after the move (in its image and
    depth range, no wall or furniture in between) — truth geometry, not what the map's rays did.
    crossed: crossed, before its grazing truncation, by at least one of the map's free-space rays
    after the move (in the whole run).
    """

    n_old: int
    n_observable: int
    n_crossed: int
    carve_s: float | None  # until 90 % of the observable old voxels are not occupied
    carve_crossed_s: float | None  # until 90 % of the crossed ones are
    carve_all_s: float | None  # until 90 % of all old voxels are (raw figure)
    final_share_observable: float
    final_share_crossed: float
    final_share_all: float


def _carving(times_s: list[float], gone: list[NDArray[np.bool_]], observable: NDArray[np.bool_],
             crossed: NDArray[np.bool_], n_old: int) -> Carving:
    def first(mask: NDArray[np.bool_]) -> float | None:
        for t, g in zip(times_s, gone, strict=True):
            if mask.any() and g[mask].mean() >= CARVED_SHARE:
                return t - LAB_CHAIR_MOVE.t_s
        return None

    def share(mask: NDArray[np.bool_]) -> float:
        return float(last[mask].mean()) if mask.any() else 0.0

    everything = np.ones(n_old, bool)
    last = gone[-1] if gone else np.zeros(n_old, bool)
    return Carving(n_old, int(observable.sum()), int(crossed.sum()), first(observable), first(crossed),
                   first(everything), share(observable), share(crossed), share(everything))


@dataclass(frozen=True)
class Wire:
    """What a depth camera's cloud costs on the socket (msgpack, the binary encoding)."""

    points_per_cloud: float
    bytes_per_cloud: float
    bytes_per_point: float


def _wire(world: FurnishedLab, t_s: float) -> Wire:
    sizes, points = [], []
    for cid in DEPTH_CAMERAS:
        msgs = SimRGBD(world, cid).clouds(SourceFrame(0, t_s, None, extra={"sim_time_s": t_s}))
        sizes.append(sum(len(encode(m, Encoding.msgpack)) for m in msgs))
        points.append(sum(len(m.xyz_q) for m in msgs))
    return Wire(float(np.mean(points)), float(np.mean(sizes)), sum(sizes) / max(1, sum(points)))


# Joint classes of the per-class 2D error (COCO-17 indices).
JOINT_CLASSES: dict[str, tuple[int, ...]] = {
    "head": (0, 1, 2, 3, 4), "shoulders": (5, 6), "elbows": (7, 8), "wrists": (9, 10),
    "hips": (11, 12), "knees": (13, 14), "ankles": (15, 16),
}


@dataclass
class JointErrors:
    """2D errors (px) of the sensors' output joints against the true projections, with per error its
    COCO joint, whether the joint was hidden in that view (by anything, `gt_occluded`) and whether
    furniture or a wall hid it (what the map can know), and whether the sensor's detector reported
    it itself: behind furniture and detected is a hallucinated joint, what occlusion flags fix."""

    err_px: list[float]
    joint: list[int]
    hidden: list[bool]
    furniture: list[bool]
    detected: list[bool]  # the sensor's own detector reported the joint (≥ 0.30), not only feedback

    def extend(self, other: JointErrors) -> None:
        for f in ("err_px", "joint", "hidden", "furniture", "detected"):
            getattr(self, f).extend(getattr(other, f))

    def mean(self, mask: NDArray[np.bool_] | None = None) -> float | None:
        e = np.asarray(self.err_px)
        e = e if mask is None else e[mask]
        return round(float(e.mean()), 3) if e.size else None

    def summary(self) -> dict[str, object]:
        j, h, f = np.asarray(self.joint), np.asarray(self.hidden, bool), np.asarray(self.furniture, bool)
        d = np.asarray(self.detected, bool)
        return {"all": self.mean(), "n": len(self.err_px), "visible": self.mean(~h),
                "occluded_by_furniture": self.mean(f), "n_occluded_by_furniture": int(f.sum()),
                "furniture_detected": self.mean(f & d), "n_furniture_detected": int((f & d).sum()),
                "per_class": {k: self.mean(np.isin(j, v)) for k, v in JOINT_CLASSES.items()}}


def _round(x: float) -> int | None:
    """A throughput figure for the JSON line; None when it was not measured (--skip-throughput)."""
    return None if np.isnan(x) else round(x)


def _mean_of_seeds(means: list[float | None]) -> float | None:
    """Mean of per-seed mean errors (each seed weighs the same), px."""
    m = [v for v in means if v is not None]
    return round(float(np.mean(m)), 3) if m else None


def _score_joints(persons: list[PersonPercept], gt_uv: NDArray[np.float64], gt_in_image: NDArray[np.bool_],
                  hidden: NDArray[np.bool_], furniture: NDArray[np.bool_], detected: NDArray[np.bool_],
                  out: JointErrors) -> None:
    """Match percepts to true persons (mean joint distance, Hungarian, 60 px gate, as bench sim) and
    record the error of every output joint of a matched person that is in the image. detected
    (N, 17): per percept, the detector's own top candidate passed the part threshold."""
    if not persons or len(gt_uv) == 0:
        return
    d, valid, pairs = match_percepts_2d(persons, gt_uv, gt_in_image)
    for gi, ni in pairs:
        j = np.flatnonzero(gt_in_image[gi] & valid[ni])
        out.err_px += d[gi, ni, j].tolist()
        out.joint += j.tolist()
        out.hidden += hidden[gi, j].tolist()
        out.furniture += furniture[gi, j].tolist()
        out.detected += detected[ni, j].tolist()


@dataclass(frozen=True)
class FlagQuality:
    """The map's occlusion flags for the true joints of every in-image person, against the sim's
    furniture/wall occlusion (the part of gt_occluded a map of static geometry can know) and
    against all of gt_occluded (people and the own head included)."""

    precision: float
    recall: float
    recall_all_hidden: float
    n_furniture_hidden: int


def _mean_flags(runs: list[FlagQuality]) -> FlagQuality:
    """Flag quality over several seeds: precision / recall weighted by the seeds' hidden joint-views."""
    w = np.array([max(1, r.n_furniture_hidden) for r in runs], dtype=np.float64)
    avg = lambda xs: float(np.average(xs, weights=w))  # noqa: E731
    return FlagQuality(avg([r.precision for r in runs]), avg([r.recall for r in runs]),
                       avg([r.recall_all_hidden for r in runs]), sum(r.n_furniture_hidden for r in runs))


def _reproj(world: FurnishedLab, args: argparse.Namespace, feedback: bool,
            vmap: SemanticVoxelMap | None) -> tuple[JointErrors, FlagQuality | None]:
    ids = sorted(world.cameras, key=lambda c: int(c.split("_")[-1]))[: args.pose_cameras]
    cameras = {cid: world.cameras[cid].model for cid in ids}
    fs = FeedbackSettings(enabled=feedback, occlusion_gate_chi2=args.occlusion_gate)
    perception = {cid: TopDownPerception(TopDownSettings(feedback=fs)) for cid in ids}
    occlusion = None
    if vmap is not None:
        from server.mapping.occlusion import occluded  # noqa: PLC0415

        def occlusion(sid: str, xyz: NDArray[np.float64]) -> NDArray[np.bool_]:
            return occluded(vmap, cameras[sid].center_world_m, xyz)

    pipeline = FusionPipeline(FusionSettings(min_hits_to_publish=3, floor_z_m=0.0), occlusion=occlusion)
    period = 1.0 / 30.0
    delays = dict.fromkeys(ids, period)
    last: dict[str, Feedback] = {}
    errors = JointErrors([], [], [], [], [])
    tp = fp = fn = tp_all = n_all = 0
    t_start = args.seconds  # after the chair moved: the map matches the furniture
    for k in range(args.frames):
        t = t_start + k * period
        views = {}
        for cid in ids:
            obs = world.observe(cid, t, k)
            center = cameras[cid].center_world_m
            joints = obs.gt_xyz_world_m[:, : obs.gt_uv_px.shape[1]]
            furniture = box_occlusion(center, joints, world.occluders_at(t)) & obs.gt_in_image
            persons = perception[cid].perceive(SourceFrame(k, t, obs.candidates), last.get(cid) if feedback else None)
            # Percepts come in detection order, then the persons only feedback knows (topdown.py).
            detected = np.zeros((len(persons), N_COCO), bool)
            for i, cand in enumerate(obs.candidates[: len(persons)]):
                detected[i] = np.asarray(cand.conf).reshape(N_COCO, -1)[:, 0] >= JOINT_CONF_THRESHOLD
            _score_joints(persons, obs.gt_uv_px, obs.gt_in_image, obs.gt_occluded, furniture, detected, errors)
            if occlusion is not None and len(joints):
                flag = occlusion(cid, joints) & obs.gt_in_image
                tp += int((flag & furniture).sum())
                fp += int((flag & ~furniture).sum())
                fn += int((~flag & furniture).sum())
                tp_all += int((flag & obs.gt_occluded).sum())
                n_all += int(obs.gt_occluded.sum())
            views[cid] = View(cid, Percepts(frame_index=k, capture_time_s=t, persons=persons), t)
        last = pipeline.process(Frameset(k, t, views), cameras, delays, t).feedback
    flags = None if occlusion is None else FlagQuality(
        tp / max(1, tp + fp), tp / max(1, tp + fn), tp_all / max(1, n_all), tp + fn)
    return errors, flags


def _reproj_runs(world: FurnishedLab, args: argparse.Namespace, vmap: SemanticVoxelMap
                 ) -> tuple[dict[str, JointErrors], FlagQuality]:
    """No feedback, feedback, feedback + occlusion flags: same world, seeds and frames."""
    none, _ = _reproj(world, args, False, None)
    fb, _ = _reproj(world, args, True, None)
    fb_occ, flags = _reproj(world, args, True, vmap)
    assert flags is not None
    return {"no_feedback": none, "feedback": fb, "feedback_occlusion": fb_occ}, flags


def main(args: argparse.Namespace) -> int:
    world = FurnishedLab(args.persons, args.seed)
    tp = Throughput(*[float("nan")] * 10) if args.skip_throughput else _throughput(world)
    wire = _wire(world, 1.0)

    vmap = SemanticVoxelMap()
    fm = load_floor_map(world.data_dir / "bonn_lab" / "map.yaml")
    prior_keys, prior_cls = floor_map_voxels(fm, vmap, world.scene.height_m, world.building.T_world_map,
                                             with_floor=False)
    vmap.add_prior(prior_keys, prior_cls)
    chair_old = world.furniture.boxes_at(0.0)[LAB_CHAIR_MOVE.index]
    probe = vmap.keys_of(np.stack(np.meshgrid(*[np.arange(chair_old[a] + 0.05, chair_old[a + 3], 0.1)
                                                for a in range(3)], indexing="ij"), -1).reshape(-1, 3))
    old = np.zeros(0, np.int64)
    crossed = np.zeros(0, bool)
    old_table = KeyTable(16)
    times, gone = [], []
    k = 0
    t = 0.0
    while t <= args.seconds:
        if t >= LAB_CHAIR_MOVE.t_s and not times:  # the chair has just moved: what was there?
            rows = vmap.index.find(probe)
            old = probe[rows >= 0][vmap.occupied()[rows[rows >= 0]]]
            old_table = KeyTable(max(16, old.size))
            old_table.insert(old)
            crossed = np.zeros(old.size, bool)
        for o, x, p in _clouds(world, t, k):
            if t >= LAB_CHAIR_MOVE.t_s and old.size:
                # The map's own carving rays, traced through a table of the old voxels only.
                ends, t_stop = vmap.carving_rays(o, x)
                hit = carve_rows(old_table.table, old_table.row_keys, vmap.grid_m(o), vmap.grid_m(ends), t_stop,
                                 vmap.voxel_m, np.full(old.size, -1, np.int64), 0)
                crossed[hit] = True
            vmap.integrate(o, x, p)
        if t >= LAB_CHAIR_MOVE.t_s:
            g = ~vmap.occupied()[vmap.index.find(old)]
            times.append(t)
            gone.append(g)
            print(f"t={t:.0f} s: old chair voxels carved: {g.mean():.0%} of {old.size}, "
                  f"{g[crossed].mean() if crossed.any() else 0:.0%} of the {int(crossed.sum())} crossed so far",
                  flush=True)
        k += 1
        t += 1.0
    observable = _visible(world, vmap.centers_m(vmap.index.find(old)), args.seconds)
    carving = _carving(times, gone, observable, crossed, old.size)
    truth = _truth(world, vmap, args.seconds)
    occ_iou, per_class = _ious(vmap, truth)
    miou = float(np.mean(list(per_class.values())))

    detectors: dict[str, NoiseModel] = {}
    if args.detector in ("hallucinating", "both"):
        detectors["hallucinating"] = HALLUCINATING_DETECTOR
    if args.detector in ("sim-default", "both"):
        detectors["sim-default"] = NoiseModel()
    seeds = list(range(args.seed, args.seed + max(1, args.seeds)))
    reproj_by: dict[str, dict[str, dict[str, object]]] = {}  # pooled over the seeds
    seeds_by: dict[str, dict[str, list[float | None]]] = {}  # per seed, overall means
    flags_by: dict[str, FlagQuality] = {}
    for name, noise in detectors.items():
        pooled: dict[str, JointErrors] = {}
        per_seed: dict[str, list[float | None]] = {}
        flag_runs = []
        for seed in seeds:
            runs, flags_s = _reproj_runs(FurnishedLab(args.persons, seed, noise=noise), args, vmap)
            flag_runs.append(flags_s)
            for k, e in runs.items():
                pooled.setdefault(k, JointErrors([], [], [], [], [])).extend(e)
                per_seed.setdefault(k, []).append(e.mean())
            print(f"reproj [{name}] seed {seed}: " + " / ".join(f"{k} {e.mean()}" for k, e in runs.items()),
                  flush=True)
        reproj_by[name] = {k: e.summary() for k, e in pooled.items()}
        seeds_by[name] = per_seed
        flags_by[name] = _mean_flags(flag_runs)
    main_detector = next(iter(reproj_by))
    reproj = {k: _mean_of_seeds(v) for k, v in seeds_by[main_detector].items()}
    flags = flags_by[main_detector]

    print_table([
        ("points/s (endpoint integration)", f"{tp.points_per_s:,.0f}"),
        ("rays/s (3D DDA carving: traversal + lookup, as the map runs it for a cloud)", f"{tp.rays_per_s:,.0f}"),
        ("rays/s (same kernel: on numba's threads / on one thread)",
         f"{tp.rays_per_s_threads:,.0f} / {tp.rays_per_s_one_thread:,.0f}"),
        ("rays/s (same rays, single-threaded reference)", f"{tp.rays_per_s_serial:,.0f}"),
        ("rays per CPU second: kernel (all threads) / kernel on one thread / reference",
         f"{tp.rays_per_cpu_s:,.0f} / {tp.rays_per_cpu_s_one_thread:,.0f} / {tp.rays_per_cpu_s_serial:,.0f}"),
        ("points/s (integration + carving)", f"{tp.points_per_s_with_carving:,.0f}"),
        ("carving rays per point (one per measured voxel)", f"{tp.rays_per_point:.2f}"),
        ("cloud on the wire: points / bytes (msgpack) / bytes per point",
         f"{wire.points_per_cloud:,.0f} / {wire.bytes_per_cloud:,.0f} / {wire.bytes_per_point:.2f}"),
        ("occupancy IoU", f"{occ_iou:.3f}"),
        ("mIoU", f"{miou:.3f}"),
        *[(f"IoU {name}", f"{v:.3f}") for name, v in per_class.items()],
        ("moved chair: old voxels / observable (centre seen by a depth camera) / crossed by a map ray",
         f"{carving.n_old} / {carving.n_observable} / {carving.n_crossed}"),
        ("carve_s: 90 % of the observable old voxels not occupied after",
         "never" if carving.carve_s is None else f"{carving.carve_s:.0f} s"),
        ("90 % of the crossed old voxels carved after",
         "never" if carving.carve_crossed_s is None else f"{carving.carve_crossed_s:.0f} s"),
        ("90 % of all old voxels carved after", "never" if carving.carve_all_s is None
         else f"{carving.carve_all_s:.0f} s"),
        ("carved at the end: observable / crossed / all", f"{carving.final_share_observable:.0%} / "
                                                          f"{carving.final_share_crossed:.0%} / "
                                                          f"{carving.final_share_all:.0%}"),
        ("voxels / occupied / prior", f"{vmap.n_voxels} / {int(vmap.occupied().sum())} / "
                                      f"{int(vmap.prior[: vmap.n_voxels].sum())}"),
        ("occlusion flags on true joints vs furniture occlusion: precision / recall",
         f"{flags.precision:.3f} / {flags.recall:.3f} ({flags.n_furniture_hidden} hidden joint-views)"),
        ("occlusion flags: recall of all hidden joints (people, own head included)", f"{flags.recall_all_hidden:.3f}"),
        ("occlusion gate: a flagged joint's detection agreeing below this χ²₂ keeps the normal fusion (0: off)",
         f"{args.occlusion_gate:g}"),
        *[(f"2D error px [{det}] {run} (pooled over seeds): all / visible / behind furniture / … and detected (n)",
           f"{r['all']} / {r['visible']} / {r['occluded_by_furniture']} / {r['furniture_detected']} "
           f"({r['n']}, {r['n_occluded_by_furniture']}, {r['n_furniture_detected']})")
          for det, runs in reproj_by.items() for run, r in runs.items()],
        *[(f"2D error px [{det}] {run}: mean of seeds {seeds} (per seed)",
           f"{_mean_of_seeds(v)} ({' / '.join(str(x) for x in v)})")
          for det, runs in seeds_by.items() for run, v in runs.items()],
        *[(f"2D error px [{det}] {run} per class (pooled over seeds)",
           " ".join(f"{c} {v}" for c, v in r["per_class"].items()))
          for det, runs in reproj_by.items() for run, r in runs.items()],
    ], "semantic voxel map, simulated lab")
    print_summary({"points_per_s": _round(tp.points_per_s), "rays_per_s": _round(tp.rays_per_s),
                   "rays_per_s_threads": _round(tp.rays_per_s_threads),
                   "rays_per_s_one_thread": _round(tp.rays_per_s_one_thread),
                   "rays_per_s_serial": _round(tp.rays_per_s_serial),
                   "rays_per_cpu_s": _round(tp.rays_per_cpu_s),
                   "rays_per_cpu_s_one_thread": _round(tp.rays_per_cpu_s_one_thread),
                   "rays_per_cpu_s_serial": _round(tp.rays_per_cpu_s_serial),
                   "points_per_s_with_carving": _round(tp.points_per_s_with_carving),
                   "bytes_per_cloud": round(wire.bytes_per_cloud), "bytes_per_point": round(wire.bytes_per_point, 2),
                   "points_per_cloud": round(wire.points_per_cloud), "miou": round(miou, 4),
                   "occupancy_iou": round(occ_iou, 4),
                   "class_iou": {k: round(v, 4) for k, v in per_class.items()}, "carve_s": carving.carve_s,
                   "carve_crossed_s": carving.carve_crossed_s,
                   "carve_all_s": carving.carve_all_s, "carve_old_voxels": carving.n_old,
                   "carve_observable_voxels": carving.n_observable, "carve_crossed_voxels": carving.n_crossed,
                   "carved_share_end": {"observable": round(carving.final_share_observable, 3),
                                        "crossed": round(carving.final_share_crossed, 3),
                                        "all": round(carving.final_share_all, 3)},
                   "reproj_px": reproj, "reproj_detector": main_detector, "reproj_seeds": seeds,
                   "reproj_px_seeds": seeds_by, "occlusion_gate_chi2": args.occlusion_gate,
                   "reproj_px_detail": reproj_by,
                   "occlusion_flags": {"precision": round(flags.precision, 3), "recall": round(flags.recall, 3),
                                       "recall_all_hidden": round(flags.recall_all_hidden, 3)},
                   "n_classes": N_CLASSES})
    return 0
