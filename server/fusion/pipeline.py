"""The fusion pipeline: one frameset of 2D percepts in, the tracked 3D scene and per-sensor
feedback out. The stages live in their own modules; this file only composes them.

    detections → drop echoes and joints flagged occluded last time → associate → triangulate
               → sanity → assign to tracks → skeleton graph → track
               → feedback (per sensor, predicted by its pipeline delay, occlusion flags)

Measured choices (Shelf 300–450 with the edge's bottom-up assembly, no feedback; synthetic walkers
from tests/server/fusion/fusion_synth.py):
- PCP 98.7 avg (actor1 100.0, actor3 97.3; actor2 has no ground truth there); the remaining
  misses are actor3's right arm in frames 300–312, triangulated consistently by 3 views 17–23 cm
  from the ground truth.
- view/person joint minimums (> 8 / > 9, reference): relaxing the view minimum to 5 or the person
  minimum to 6 leaves PCP at 98.7; the latter adds 2 short spurious tracks — reference kept.
- seeding association from the tracks: same PCP on Shelf, 3 tracks instead of 6 (fewer spurious
  births); on crowded synthetic walkers 4 vs 6 and 0 vs 2 id switches — kept on.
- personal running bone lengths vs the table: synthetic (people 0.9–1.1× scale) −0.1 to −0.4 mm
  MPJPE, Shelf 98.6 vs 98.7 — no clear gain, off by default.
- birth delay: min_hits_to_publish = 11 (reference "> 10") costs Shelf PCP 98.7 → 90.0 (the first
  frames are lost); per-frame benchmarks must use 1.
- feedback: 2D joints that echo the feedback sent to their sensor are ignored (echo.py); with
  that, Shelf 300–450 with the sensors using feedback scores the same 98.67, and the simulated
  16-camera loop no longer drifts (MPJPE 31.5 mm with / 31.0 mm without feedback, was 107 mm).
- per-joint covariance in the DLT weights (w = c/(‖row‖·σ)): sim MPJPE 35.2 → 37.0 mm without
  feedback, Shelf 98.67 → 98.54 — not used; the covariance only feeds the unscented transform.
- CPU: the per-joint maths of every stage runs in numba kernels (skeleton LM along the bone tree,
  triangulation with leave-one-out, KF step and prediction, feedback's unscented projection,
  epipolar distances and seed costs, normalised keypoint covariances), each kept equal by a test to
  the numpy or closed-form reference; batched numpy over 3×3 blocks was bound by call overhead.
  Shelf 300–600 offline, fusion CPU per frameset p50 / p95: 4.2–4.7 / 6.3–7 ms → 2.0 / 2.5 ms, outputs
  equal to 1e-14 m; live (5 sensor processes, this 2-core machine) fusion wall 2.7 / 7.4 ms.
  The kernels compile when this package is first imported in a checkout (~25 s CPU, cached in
  __pycache__; later imports ~1 s).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.joints import N_BODY, N_COCO, PELVIS
from api.messages import Feedback
from api.rest import Person3D, SceneState
from server.fusion import sanity
from server.fusion.associate import associate
from server.fusion.detections import stack_detections
from server.fusion.echo import EchoFilter
from server.fusion.feedback import OcclusionTest, build_feedback_batch
from server.fusion.occluded import OccludedJoints
from server.fusion.skeleton import SkeletonInput, SkeletonSolver, body_from_coco, default_bones, refine
from server.fusion.track import DEATH_S, GATE_M, GATE_SIGMA_V_MPS, KF_ACCEL_PSD, Track, Tracker, VelocityModel
from server.fusion.triangulate import CovarianceMethod, triangulate
from server.fusion.types import Frameset, FusionOutput


@dataclass
class FusionSettings:
    """Every tunable of the fusion maths. Defaults from ../shared/docs/reference-parameters.md
    ("Backend: human pose") unless the comment says a measurement chose otherwise."""

    min_joint_conf: float = 0.3
    # Reference: a view needs > 8 valid joints, a person > 9.
    min_view_joints: int = 9
    min_person_joints: int = 10
    epipolar_gate: float = 0.05
    seed_from_tracks: bool = True
    seed_gate: float = 0.05
    reproj_gate: float = 0.05
    loo_improvement: float = 0.9
    # First-order propagation is nearer Monte Carlo than the UT and cheaper (triangulate.py).
    triangulation_covariance: CovarianceMethod = "linear"
    max_joint_root_dist_m: float = sanity.MAX_JOINT_ROOT_DIST_M
    floor_z_m: float | None = None  # world z-up floor height; None = unknown (no feet check)
    max_feet_above_floor_m: float = sanity.MAX_FEET_ABOVE_FLOOR_M
    merge_dist_m: float = sanity.MERGE_MEAN_DIST_M
    personal_bones: bool = False
    skeleton_solver: SkeletonSolver = "numpy"  # same graph/optimum as "gtsam", shorter tail (skeleton.py)
    velocity_model: VelocityModel = "kf"
    accel_psd: float = KF_ACCEL_PSD
    death_s: float = DEATH_S
    tentative_death_s: float = 0.2
    # Reference: published after > 10 observations. Benchmarks scored per frame (Shelf PCP) use 1:
    # a birth delay only loses frames there, false positives cost nothing.
    min_hits_to_publish: int = 11
    gate_m: float = GATE_M
    gate_sigma_v_mps: float = GATE_SIGMA_V_MPS
    publish_unseen_s: float = 0.3  # a confirmed track missed this long is not reported (still alive)
    default_pipeline_delay_s: float = 0.10  # reference: 0.10 s initial pipeline delay
    feedback: bool = True
    # 2D joints equal to feedback sent to their sensor are the backend's own prediction coming
    # back, not measurements: ignored (echo.py has the measurement).
    ignore_echo: bool = True
    # Joints the feedback flagged occluded in a view (the map's ray test) are left out of that
    # view's association and triangulation in the next frameset (occluded.py; mission §2). Measured
    # on the furnished lab (8 cameras, 4 persons, map from 40 s of clouds, 150 framesets, one run)
    # with its hallucinating detector (occluded joints at 0.30-0.60, furniture.HALLUCINATING_DETECTOR):
    # sensors using feedback MPJPE 91.0 → 88.9 mm, ID switches 2 → 0, 2D 5.76 → 5.71 px; sensors
    # ignoring feedback 92.5 → 92.2 mm, 4 → 2. With observe's default detector (occluded joints mostly
    # below 0.30) no gain: 92.8 mm both with feedback, 90.8 → 91.5 mm without. Detections matched
    # their tracks 124/124. (That run counted 12 of 98 flags as occluded in the sim's truth; it was
    # before the cloud outlier fix c3bfac7, and `bench map` now measures flag precision 0.97 /
    # recall 0.91 against the furniture occlusion truth.)
    drop_occluded: bool = True


class FusionPipeline:
    """Implements server.fusion.types.Pipeline."""

    def __init__(
        self, settings: FusionSettings | None = None, occlusion: OcclusionTest | None = None
    ) -> None:
        self.settings = settings or FusionSettings()
        self.occlusion = occlusion
        self.echo = EchoFilter()
        s = self.settings
        self.occluded = OccludedJoints(min_conf=s.min_joint_conf)
        self.tracker = Tracker(
            velocity_model=s.velocity_model, accel_psd=s.accel_psd, death_s=s.death_s,
            tentative_death_s=s.tentative_death_s, min_hits_to_publish=s.min_hits_to_publish,
            gate_m=s.gate_m, gate_sigma_v_mps=s.gate_sigma_v_mps, merge_dist_m=s.merge_dist_m)

    def process(
        self,
        frameset: Frameset,
        cameras: Mapping[str, CameraModel],
        pipeline_delay_s: Mapping[str, float],
        now_s: float,
    ) -> FusionOutput:
        t_start, cpu_start = time.perf_counter(), time.thread_time()
        s = self.settings
        t = frameset.capture_time_s
        det = stack_detections(frameset, cameras)
        if s.ignore_echo:
            det = self.echo.drop(det)
        if s.drop_occluded:
            det = self.occluded.drop(det)

        # 1. association, seeded by the tracks' predictions
        pred, pred_cov = self.tracker.predict(t)
        usable = (det.conf >= s.min_joint_conf).sum(axis=1) >= s.min_view_joints
        assoc = associate(det, usable, pred[:, :N_COCO] if s.seed_from_tracks else None,
                          epipolar_gate=s.epipolar_gate, seed_gate=s.seed_gate,
                          min_joint_conf=s.min_joint_conf)

        # 2. triangulation and plausibility
        tri = triangulate(det, assoc.members, min_conf=s.min_joint_conf, reproj_gate=s.reproj_gate,
                          loo_improvement=s.loo_improvement, covariance=s.triangulation_covariance)
        xyz_body, cov_body = body_from_coco(tri.xyz_m, tri.cov_m2)
        far = sanity.far_joints(xyz_body, s.max_joint_root_dist_m)
        xyz_body[far] = np.nan
        conf_body = np.concatenate([tri.conf, np.minimum(tri.conf[:, [5]], tri.conf[:, [6]]),
                                    np.minimum(tri.conf[:, [11]], tri.conf[:, [12]])], axis=1)
        n_joints = np.isfinite(xyz_body[:, :N_COCO, 0]).sum(axis=1)
        keep = (n_joints >= s.min_person_joints) & ~sanity.feet_off_floor(
            xyz_body[:, :N_COCO], s.floor_z_m, s.max_feet_above_floor_m)
        keep &= ~sanity.duplicates(np.where(keep[:, None, None], xyz_body, np.nan),
                                   np.where(keep, n_joints, -1).astype(np.float64), s.merge_dist_m)
        xyz_body, cov_body, conf_body = xyz_body[keep], cov_body[keep], conf_body[keep]

        # 3. skeleton graph, initialised from the assigned tracks' predictions
        assignment = self.tracker.assign(xyz_body, t, pred)
        skel_in = self._skeleton_input(xyz_body, cov_body, assignment, pred, pred_cov)
        skel = refine(skel_in, s.skeleton_solver)

        # 4. tracking
        self.tracker.update(t, assignment, skel, xyz_body, conf_body)
        published = self.tracker.published(t, s.publish_unseen_s)

        # 5. scene and feedback: the tracks at the frameset time and at each sensor's next capture,
        # predicted in one call (row 0 = scene, rows 1… = sensors)
        view_t = det.capture_time_s
        t_fb = view_t + np.array([pipeline_delay_s.get(sid, s.default_pipeline_delay_s)
                                  for sid in det.sensor_ids])
        x_all, c_all = self.tracker.predict_tracks(published, np.concatenate([[t], t_fb]))
        x_pub, c_pub = x_all[0], c_all[0]
        scene = SceneState(frameset_id=frameset.frameset_id, capture_time_s=t,
                           persons=self._persons3d(published, x_pub, c_pub),
                           sensors_in_frameset=list(det.sensor_ids))
        feedback: dict[str, Feedback] = {}
        if s.feedback and det.sensor_ids:
            x_fb, c_fb = x_all[1:], c_all[1:]  # (S, T, 19, …)
            conf = np.stack([tr.conf[:N_COCO] for tr in published]) if published else np.zeros((0, N_COCO))
            batch = build_feedback_batch(
                det.sensor_ids, det.cameras, [tr.track_id for tr in published], x_fb[:, :, :N_COCO],
                c_fb[:, :, :N_COCO], conf, frameset_id=frameset.frameset_id, capture_time_s=t_fb.tolist(),
                source_capture_time_s=view_t.tolist(), now_s=now_s, occlusion=self.occlusion)
            feedback = batch.messages
            if s.ignore_echo:
                self.echo.record_points(det.sensor_ids, t_fb, batch.uv_px, batch.sent)
            if s.drop_occluded:
                self.occluded.record(det.sensor_ids, t_fb, batch.uv_px, batch.sent, batch.occluded)
        fusion_cpu_ms = (time.thread_time() - cpu_start) * 1e3  # stopped first: its interval lies inside the wall one
        fusion_ms = (time.perf_counter() - t_start) * 1e3
        scene.fusion_ms = fusion_ms
        return FusionOutput(scene=scene, feedback=feedback, fusion_ms=fusion_ms, fusion_cpu_ms=fusion_cpu_ms)

    # ---- helpers --------------------------------------------------------------------------------
    def _skeleton_input(
        self, xyz_body: NDArray[np.float64], cov_body: NDArray[np.float64], assignment: NDArray[np.int64],
        pred: NDArray[np.float64], pred_cov: NDArray[np.float64],
    ) -> SkeletonInput:
        """Skeleton graph input; pred/pred_cov: (T, 19, …) all tracks predicted to the frameset time."""
        K = xyz_body.shape[0]
        has = assignment >= 0
        idx = np.where(has, assignment, 0)
        if len(pred):
            pred_x = np.where(has[:, None, None], pred[idx], np.nan)
            pred_c = np.where(has[:, None, None, None], pred_cov[idx], np.nan)
        else:
            pred_x, pred_c = np.full((K, N_BODY, 3), np.nan), np.full((K, N_BODY, 3, 3), np.nan)
        bone_mean, bone_sigma = default_bones(K)
        if self.settings.personal_bones:
            for k in np.flatnonzero(has):
                bone_mean[k], bone_sigma[k] = self.tracker.tracks[int(assignment[k])].bones(True)
        return SkeletonInput(xyz_body, cov_body, pred_x, pred_c, bone_mean, bone_sigma)

    @staticmethod
    def _persons3d(tracks: Sequence[Track], x: NDArray[np.float64], c: NDArray[np.float64]) -> list[Person3D]:
        """x (T, 19, 3), c (T, 19, 3, 3): the tracks at the frameset time."""
        if not tracks:
            return []
        ok = np.isfinite(x[..., 0]) & np.all(np.isfinite(c), axis=(-1, -2))
        largest = np.linalg.eigvalsh(np.where(ok[..., None, None], c, np.eye(3)))[..., -1]
        sigma = np.sqrt(np.maximum(largest, 0.0))
        xs, sig, oks = x.tolist(), sigma.tolist(), ok.tolist()
        out = []
        for i, tr in enumerate(tracks):
            v = tr.v[PELVIS]
            # model_construct: every field is built here from finite-checked arrays (ok masks, the
            # velocity's isfinite), so validation only repeats those checks.
            out.append(Person3D.model_construct(
                track_id=tr.track_id,
                joints_xyz_m=[xs[i][j] if oks[i][j] else None for j in range(N_BODY)],
                joint_sigma_m=[sig[i][j] if oks[i][j] else None for j in range(N_BODY)],
                velocity_mps=v.tolist() if np.all(np.isfinite(v)) else [0.0, 0.0, 0.0],
                age_frames=tr.hits))
        return out


def fuse_offline(
    framesets: Sequence[Frameset], cameras: Mapping[str, CameraModel], settings: FusionSettings | None = None,
    pipeline_delay_s: Mapping[str, float] | None = None,
) -> list[FusionOutput]:
    """Run a fresh pipeline over framesets in order (benchmarks, tests); now_s = capture time."""
    pipe = FusionPipeline(settings)
    delays = pipeline_delay_s or {}
    return [pipe.process(fs, cameras, delays, fs.capture_time_s) for fs in framesets]
