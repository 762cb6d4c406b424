"""What a simulated top-down keypoint detector reports for one camera frame, with ground truth.

The model, per camera frame (all vectorised over persons × joints):
- projection with the camera's distortion (api.camera.CameraModel.project);
- occlusion: the segment camera → joint meets a furniture box (slab test) or a sphere of another
  person's body (spheres on joints, bones and torso); the face is hidden from behind, the far ear
  from the side;
- a person is detected when enough of it is in view (and not randomly missed); its box is the
  extent of its keypoints, padded;
- per joint: Gaussian pixel noise σ = min(σ_max, σ0 + k_d·depth + k_b·blur) (blur = pixel streak
  during the exposure), ×occluded factor when occluded; confidence from the person's size in the
  image, low when occluded; occluded joints are sometimes missing, visible ones randomly dropped;
  joints out of the frame are missing;
- K = 2 candidates per joint: the second is the mirror joint's location (what a heatmap's second
  peak usually is) at lower confidence; occasional left/right swaps put the partner's location on
  top and the true one second;
- occasional false-positive persons.
Randomness comes from a generator seeded by (seed, camera index, frame index): reproducible, and
independent between cameras and frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.joints import BONE_PAIRS, COCO_FLIP, N_BODY, N_COCO, B
from edge_client.perception.candidates import TopDownCandidates
from edge_client.sim.scenes import SimCamera, project_in_image

K_CANDIDATES: Final = 2
_FLIP: Final = np.array(COCO_FLIP)
_LR_PAIRS: Final = np.array([(i, COCO_FLIP[i]) for i in range(N_COCO) if COCO_FLIP[i] > i])  # (8, 2)


@dataclass(frozen=True)
class NoiseModel:
    """Parameters of the simulated detector (pixels of the streamed image, probabilities per event)."""

    sigma_base_px: float = 2.0
    sigma_per_m_px: float = 0.3  # σ grows with camera depth (smaller crops, coarser heatmaps)
    sigma_blur: float = 0.3  # σ per pixel of motion streak during the exposure
    sigma_max_px: float = 5.0
    exposure_s: float = 1.0 / 60.0
    occluded_sigma_factor: float = 3.0
    occluded_missing_p: float = 0.35  # occluded joints: missing, else low confidence + large error
    occluded_conf: tuple[float, float] = (0.05, 0.35)
    visible_conf: tuple[float, float] = (0.45, 0.92)  # small/far … large/near person
    conf_jitter: float = 0.05
    conf_range: tuple[float, float] = (0.3, 0.95)  # visible joints stay within this
    full_size_px: float = 300.0  # box height at which a person gets the top confidence
    dropout_p: float = 0.03
    swap_p: float = 0.01  # per person and left/right joint pair (~8 % of persons have one)
    second_candidate_p: float = 0.5
    miss_p: float = 0.02  # a detectable person is missed …
    occluded_miss_gain: float = 0.5  # … plus this × (occluded share of its in-image joints)²
    min_visible_joints: int = 4
    min_box_height_px: float = 20.0
    false_positive_p: float = 0.05  # per frame
    box_pad: float = 0.1  # fraction of the keypoint extent added on each side


@dataclass
class SimObservation:
    """One camera frame of the simulated detector plus ground truth.

    candidates: detector output, sorted by score; candidate_person_ids (N,) the true person id of
    each (-1 = false positive); candidate_swapped (N, 17) joints whose top candidate is the
    left/right partner's location. Ground truth over all P world persons: gt_person_ids (P,),
    gt_xyz_world_m (P, 19, 3) BODY19, gt_uv_px (P, 17, 2) distorted pixels (NaN behind the camera),
    gt_in_image (P, 17), gt_occluded (P, 17) (in the image but hidden by furniture, another person
    or the own head), gt_visible = in image and not occluded.
    """

    camera_id: str
    frame_index: int
    t_s: float
    candidates: list[TopDownCandidates]
    candidate_person_ids: NDArray[np.int64]
    candidate_swapped: NDArray[np.bool_]
    gt_person_ids: NDArray[np.int64]
    gt_xyz_world_m: NDArray[np.float64]
    gt_uv_px: NDArray[np.float64]
    gt_in_image: NDArray[np.bool_]
    gt_occluded: NDArray[np.bool_]
    gt_visible: NDArray[np.bool_] = field(init=False)

    def __post_init__(self) -> None:
        self.gt_visible = self.gt_in_image & ~self.gt_occluded


def _occluder_spheres() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """W (M, 19) mixing body joints into sphere centres, radii (M,) metres: a coarse body volume."""
    rows: list[NDArray[np.float64]] = []
    radii: list[float] = []
    joint_r = {"nose": 0.10, "neck": 0.10, "pelvis": 0.14, "l_hip": 0.10, "r_hip": 0.10,
               "l_shoulder": 0.07, "r_shoulder": 0.07}
    for name, r in joint_r.items():
        w = np.zeros(N_BODY)
        w[B[name]] = 1.0
        rows.append(w)
        radii.append(r)
    for f in (0.3, 0.6):  # torso between pelvis and neck
        w = np.zeros(N_BODY)
        w[B["pelvis"]], w[B["neck"]] = 1 - f, f
        rows.append(w)
        radii.append(0.15)
    for a, b in BONE_PAIRS:  # limb midpoints (thighs, shins, arms)
        if {int(a), int(b)} & {B["pelvis"], B["neck"], B["nose"]}:
            continue
        if max(a, b) <= 4:  # face bones are covered by the head sphere
            continue
        for f in (0.33, 0.67):
            w = np.zeros(N_BODY)
            w[a], w[b] = 1 - f, f
            rows.append(w)
            radii.append(0.06)
    return np.stack(rows), np.array(radii)


_SPHERE_W, _SPHERE_R = _occluder_spheres()

# A standing person facing the camera, COCO-17, as fractions of its box (u right, v down): the
# false positives' skeleton before noise.
_FP_TEMPLATE: Final = np.array([
    [0.50, 0.07], [0.54, 0.05], [0.46, 0.05], [0.59, 0.07], [0.41, 0.07], [0.68, 0.20], [0.32, 0.20],
    [0.75, 0.36], [0.25, 0.36], [0.78, 0.50], [0.22, 0.50], [0.62, 0.52], [0.38, 0.52], [0.62, 0.73],
    [0.38, 0.73], [0.62, 0.95], [0.38, 0.95],
])


def joint_sigma_px(
    noise: NoiseModel, depth_m: NDArray[np.float64], blur_px: NDArray[np.float64], occluded: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """Keypoint pixel noise σ (px), shapes broadcast: min(σ_max, σ0 + k_d·depth + k_b·blur), × the
    occluded factor where occluded."""
    sigma = np.minimum(
        noise.sigma_max_px, noise.sigma_base_px + noise.sigma_per_m_px * depth_m + noise.sigma_blur * blur_px
    )
    return np.where(occluded, noise.occluded_sigma_factor * sigma, sigma)


def box_occlusion(
    center_m: NDArray[np.float64], xyz_m: NDArray[np.float64], boxes_m: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """Whether the segment camera centre (3,) → point xyz_m (..., 3) meets any box (B, 6).

    Slab test vectorised over points × boxes; a point inside a box counts as occluded.
    """
    if boxes_m.shape[0] == 0:
        return np.zeros(xyz_m.shape[:-1], dtype=bool)
    d = xyz_m - center_m
    inv = 1.0 / np.where(d == 0, 1e-12, d)
    t_lo = (boxes_m[:, :3] - center_m) * inv[..., None, :]  # (..., B, 3)
    t_hi = (boxes_m[:, 3:] - center_m) * inv[..., None, :]
    t_enter = np.minimum(t_lo, t_hi).max(axis=-1)
    t_exit = np.maximum(t_lo, t_hi).min(axis=-1)
    hit = (t_enter <= t_exit) & (t_exit > 0.0) & (t_enter < 1.0)
    return hit.any(axis=-1)


def person_occlusion(
    center_m: NDArray[np.float64], joints_m: NDArray[np.float64], body_m: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """Whether another person's body hides each joint: joints_m (P, 17, 3), body_m (P, 19, 3) -> (P, 17).

    A joint is hidden when its ray from the camera centre (3,) passes through a body sphere of a
    different person whose centre is nearer the camera than the joint by more than its radius.
    """
    P = joints_m.shape[0]
    hidden = np.zeros(joints_m.shape[:2], dtype=bool)
    if P < 2:
        return hidden
    M = _SPHERE_R.shape[0]
    S = np.matmul(_SPHERE_W, body_m) - center_m  # (P, M, 3); matmul: 3 µs, einsum 29 µs
    D = joints_m - center_m  # (P, 17, 3)
    # Cull with one bounding sphere per person: which (joint ray, other person) pairs can meet.
    c = S.mean(axis=1)  # (P, 3)
    rad = np.sqrt(((S - c[:, None]) ** 2).sum(-1)).max(axis=1) + _SPHERE_R.max()
    Df = D.reshape(-1, 3)
    dd = np.einsum("nc,nc->n", Df, Df)
    dc = Df @ c.T  # (P·17, P)
    tc = np.clip(dc / dd[:, None], 0.0, 1.0)
    near = tc * tc * dd[:, None] - 2.0 * tc * dc + np.einsum("pc,pc->p", c, c)[None, :] < rad**2
    near &= np.repeat(np.arange(P), N_COCO)[:, None] != np.arange(P)[None, :]
    rows = np.flatnonzero(near.any(axis=1))
    if rows.size == 0:
        return hidden
    cols_p = np.flatnonzero(near[rows].any(axis=0))
    Sk = S[cols_p].reshape(-1, 3)
    r = np.tile(_SPHERE_R, cols_p.size)
    owner = np.repeat(cols_p, M)
    Dn, ddn = Df[rows], dd[rows]
    dw = Dn @ Sk.T  # (n, K)
    t = np.clip(dw / ddn[:, None], 0.0, 1.0)
    dist2 = t * t * ddn[:, None] - 2.0 * t * dw + np.einsum("kc,kc->k", Sk, Sk)[None, :]
    norm = np.sqrt(ddn)[:, None]
    hit = (dist2 < r * r) & (dw / norm < norm - r) & (owner[None, :] != (rows // N_COCO)[:, None])
    hidden.reshape(-1)[rows] = hit.any(axis=1)
    return hidden


# Facing-away threshold: cosine between the head's forward direction and the camera's view of it.
_FACE_AWAY_COS: Final = 0.2
_FAR_EAR_COS: Final = 0.5


def head_self_occlusion(center_m: NDArray[np.float64], body_m: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Face joints hidden by the person's own head: body_m (P, 19, 3) -> (P, 17).

    Seen from behind (the camera's horizontal view direction within ~78° of the face's forward
    direction), nose and eyes are hidden; seen from the side, the far ear is.
    """
    hidden = np.zeros((body_m.shape[0], N_COCO), dtype=bool)
    fwd = (body_m[:, B["nose"]] - body_m[:, B["neck"]])[:, :2]
    left = (body_m[:, B["l_ear"]] - body_m[:, B["r_ear"]])[:, :2]
    view = (body_m[:, B["nose"]] - center_m)[:, :2]
    view /= np.maximum(np.linalg.norm(view, axis=-1, keepdims=True), 1e-9)
    away = np.einsum("pc,pc->p", fwd, view) / np.maximum(np.linalg.norm(fwd, axis=-1), 1e-9)
    side = np.einsum("pc,pc->p", left, view) / np.maximum(np.linalg.norm(left, axis=-1), 1e-9)
    hidden[:, [B["nose"], B["l_eye"], B["r_eye"]]] = (away > _FACE_AWAY_COS)[:, None]
    hidden[:, B["l_ear"]] = side > _FAR_EAR_COS
    hidden[:, B["r_ear"]] = side < -_FAR_EAR_COS
    return hidden


def observe_frame(
    camera: SimCamera,
    t_s: float,
    frame_index: int,
    xyz_world_m: NDArray[np.float64],
    xyz_prev_world_m: NDArray[np.float64],
    person_ids: NDArray[np.int64],
    boxes_m: NDArray[np.float64],
    seed: int,
    noise: NoiseModel,
) -> SimObservation:
    """The detector output of `camera` for BODY19 joints xyz_world_m (P, 19, 3) at t_s.

    xyz_prev_world_m: the same joints `noise.exposure_s` earlier (motion blur).
    """
    nm = noise
    rng = np.random.default_rng([seed, 0xCA3, camera.index, frame_index])
    P = xyz_world_m.shape[0]
    model = camera.model
    J = xyz_world_m[:, :N_COCO]
    uv_all, z_all, inside_all = project_in_image(model, np.stack([J, xyz_prev_world_m[:, :N_COCO]]))
    uv, z, inside = uv_all[0], z_all[0], inside_all[0]
    blur = np.linalg.norm(uv - uv_all[1], axis=-1)
    C = model.center_world_m
    occluded = box_occlusion(C, J, boxes_m) | person_occlusion(C, J, xyz_world_m)
    occluded |= head_self_occlusion(C, xyz_world_m)
    occluded &= inside
    visible = inside & ~occluded

    # One batch of random numbers per frame (cheap, and a fixed draw order per frame).
    gauss = rng.standard_normal((P, N_COCO, 2))
    U = rng.random((P, N_COCO, 7))
    Up = rng.random((P, 2))
    Upair = rng.random((P, _LR_PAIRS.shape[0]))

    sigma = np.where(inside, joint_sigma_px(nm, z, blur, occluded), 0.0)
    uv_noisy = np.where(inside[..., None], uv, 0.0) + sigma[..., None] * gauss

    v_in = np.where(inside, uv[..., 1], np.nan)
    any_in = inside.any(axis=1)
    box_h = np.where(any_in, np.max(np.where(inside, v_in, -1e9), axis=1) - np.min(
        np.where(inside, v_in, 1e9), axis=1), 0.0)
    size = np.clip(box_h / nm.full_size_px, 0.0, 1.0)
    c_lo, c_hi = nm.visible_conf
    conf_vis = np.clip(
        c_lo + (c_hi - c_lo) * np.sqrt(size)[:, None] + nm.conf_jitter * (2 * U[..., 0] - 1), *nm.conf_range
    )
    o_lo, o_hi = nm.occluded_conf
    conf_occ = o_lo + (o_hi - o_lo) * U[..., 1]
    occ_kept = occluded & (U[..., 2] >= nm.occluded_missing_p)
    conf = np.where(visible, conf_vis, np.where(occ_kept, conf_occ, 0.0))
    conf = np.where(visible & (U[..., 3] < nm.dropout_p), 0.0, conf)

    # Left/right swaps per joint pair, only where both joints have a candidate.
    has = conf > 0
    pair_ok = has[:, _LR_PAIRS[:, 0]] & has[:, _LR_PAIRS[:, 1]] & (Upair < nm.swap_p)
    swapped = np.zeros((P, N_COCO), dtype=bool)
    swapped[:, _LR_PAIRS[:, 0]] = pair_ok
    swapped[:, _LR_PAIRS[:, 1]] = pair_ok

    cand_uv = np.empty((P, N_COCO, K_CANDIDATES, 2))
    cand_conf = np.zeros((P, N_COCO, K_CANDIDATES))
    partner_uv = uv_noisy[:, _FLIP]
    partner_conf = conf[:, _FLIP]
    # Top candidate: own location, or the partner's when swapped.
    cand_uv[:, :, 0] = np.where(swapped[..., None], partner_uv, uv_noisy)
    cand_conf[:, :, 0] = np.where(swapped, partner_conf * (0.8 + 0.2 * U[..., 4]), conf)
    # Second candidate: the true location under a swap, else (sometimes) the mirror joint's.
    has_mirror = (partner_conf > 0) & (_FLIP != np.arange(N_COCO))
    second_mirror = has & has_mirror & (U[..., 5] < nm.second_candidate_p)
    cand_uv[:, :, 1] = np.where(swapped[..., None], uv_noisy, partner_uv)
    second_conf = np.where(
        swapped,
        conf * (0.4 + 0.4 * U[..., 6]),
        np.where(second_mirror, partner_conf * (0.1 + 0.3 * U[..., 6]), 0.0),
    )
    cand_conf[:, :, 1] = np.minimum(second_conf, 0.95 * cand_conf[:, :, 0])
    w, h = model.width_px, model.height_px
    cand_uv[..., 0] = np.clip(cand_uv[..., 0], 0.0, w - 1.0)
    cand_uv[..., 1] = np.clip(cand_uv[..., 1], 0.0, h - 1.0)

    n_valid = (cand_conf[:, :, 0] > 0).sum(axis=1)
    occ_frac = occluded.sum(axis=1) / np.maximum(inside.sum(axis=1), 1)
    detected = (
        (visible.sum(axis=1) >= nm.min_visible_joints)
        & (n_valid >= nm.min_visible_joints)
        & (box_h >= nm.min_box_height_px)
        & (Up[:, 0] >= nm.miss_p + nm.occluded_miss_gain * occ_frac**2)
    )

    # Boxes: the extent of the top candidates, padded (more above the head), inside the image.
    valid = (cand_conf[:, :, 0] > 0)[..., None]
    b_lo = np.where(valid, cand_uv[:, :, 0], np.inf).min(axis=1)
    b_hi = np.where(valid, cand_uv[:, :, 0], -np.inf).max(axis=1)
    pad = nm.box_pad * np.where(detected[:, None], b_hi - b_lo, 0.0) + 4.0
    boxes = np.concatenate([b_lo - pad * np.array([1.0, 1.5]), b_hi + pad], axis=1)
    boxes = np.clip(boxes, 0.0, np.array([w - 1.0, h - 1.0, w - 1.0, h - 1.0]))
    scores = (cand_conf[:, :, 0].sum(axis=1) / np.maximum(n_valid, 1)) * (0.9 + 0.1 * Up[:, 1])

    det = np.flatnonzero(detected)
    cands = [TopDownCandidates(boxes[p], float(scores[p]), cand_uv[p], cand_conf[p]) for p in det]
    ids = [int(person_ids[p]) for p in det]
    swaps = [swapped[p] for p in det]

    if rng.random() < nm.false_positive_p:
        cands.append(_false_positive(rng, w, h))
        ids.append(-1)
        swaps.append(np.zeros(N_COCO, dtype=bool))

    order = np.argsort([-c.score for c in cands], kind="stable")
    return SimObservation(
        camera_id=camera.camera_id,
        frame_index=frame_index,
        t_s=t_s,
        candidates=[cands[i] for i in order],
        candidate_person_ids=np.array([ids[i] for i in order], dtype=np.int64),
        candidate_swapped=np.array([swaps[i] for i in order], dtype=bool).reshape(-1, N_COCO),
        gt_person_ids=np.asarray(person_ids, dtype=np.int64),
        gt_xyz_world_m=xyz_world_m,
        gt_uv_px=uv,
        gt_in_image=inside,
        gt_occluded=occluded,
    )


def _false_positive(rng: np.random.Generator, w: int, h: int) -> TopDownCandidates:
    """A spurious person: a template skeleton in a random box, low confidences."""
    bh = rng.uniform(60.0, 200.0)
    bw = 0.45 * bh
    x0 = rng.uniform(0.0, max(w - bw, 1.0))
    y0 = rng.uniform(0.0, max(h - bh, 1.0))
    uv = np.array([x0, y0]) + _FP_TEMPLATE * np.array([bw, bh]) + 0.05 * bh * rng.standard_normal((N_COCO, 2))
    uv = np.clip(uv, 0.0, np.array([w - 1.0, h - 1.0]))
    conf = np.zeros((N_COCO, K_CANDIDATES))
    conf[:, 0] = np.where(rng.random(N_COCO) < 0.8, rng.uniform(0.1, 0.55, N_COCO), 0.0)
    cand_uv = np.repeat(uv[:, None, :], K_CANDIDATES, axis=1)
    valid = conf[:, 0] > 0
    pts = uv[valid] if valid.any() else uv
    pad = 0.1 * (pts.max(axis=0) - pts.min(axis=0)) + 4.0
    box = np.clip(np.concatenate([pts.min(axis=0) - pad, pts.max(axis=0) + pad]), 0.0,
                  np.array([w - 1.0, h - 1.0, w - 1.0, h - 1.0]))
    score = float(rng.uniform(0.3, 0.6))
    return TopDownCandidates(box, score, cand_uv, conf)
