"""Simulated bodies: bone lengths per person and an articulated pose from a few gait parameters.

Every joint is placed as parent + bone length × unit direction, so the 18 bones of api.joints.BONES
keep their sampled length in every pose. Body frame: x forward, y left, z up; the pose is rotated
by the heading (yaw about world z) and translated to the floor position.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from api.joints import BODY19, BONE_MEAN_M, BONE_SIGMA_M, BONES, N_BODY, B

# Height range of simulated people (brief: ~1.55–1.95 m).
HEIGHT_RANGE_M: Final = (1.55, 1.95)
# Ankle joint above the sole, and crown of the head above the nose (anthropometric averages).
ANKLE_HEIGHT_M: Final = 0.08
CROWN_ABOVE_NOSE_M: Final = 0.11
# Bone lengths of one person co-vary (tall people have long legs *and* arms); correlation of the
# common size factor with every bone.
SIZE_CORRELATION: Final = 0.8
# The table's face σ (nose–eye 0.035 on 0.05) reflects detector spread more than anatomy; cap
# the simulated spread of any bone at this fraction of its mean so faces stay plausible.
MAX_RELATIVE_SIGMA: Final = 0.25

# Gait: typical textbook values for level walking (e.g. Winter, "Biomechanics and Motor Control of
# Human Movement"): hip flexion/extension ±25°, knee up to ~55–60° in swing, arm swing ±20° at a
# normal ~1.3 m/s, stride (two steps) ≈ 1.6 leg lengths.
NORMAL_SPEED_M_S: Final = 1.3
HIP_SWING_RAD: Final = np.deg2rad(25.0)
KNEE_FLEX_RAD: Final = np.deg2rad(55.0)
ARM_SWING_RAD: Final = np.deg2rad(20.0)
ELBOW_BASE_RAD: Final = np.deg2rad(12.0)
TORSO_LEAN_RAD: Final = np.deg2rad(6.0)  # forward lean at normal speed
STRIDE_PER_LEG_LENGTH: Final = 1.6

_BONE_INDEX = {(a, b): i for i, (a, b, _, _) in enumerate(BONES)}
# The nose sits this fraction of the neck–nose bone above the neck (its direction's z component).
_NOSE_RISE: Final = 0.94


def _lr_partner(j: int) -> int:
    name = BODY19[j]
    if name.startswith("l_"):
        return B["r_" + name[2:]]
    if name.startswith("r_"):
        return B["l_" + name[2:]]
    return j


def _mirror_index() -> NDArray[np.int64]:
    """For every bone, the index of its left/right mirror (itself for centre bones); left and
    right bones share one sample (bodies are symmetric)."""
    out = np.arange(len(BONES))
    for i, (a, b, _, _) in enumerate(BONES):
        out[i] = _BONE_INDEX[(_lr_partner(a), _lr_partner(b))]
    return out


MIRROR_BONE: Final = _mirror_index()


def bone(parent: str, child: str) -> int:
    """Index into BONES of the bone parent → child (body-model joint names)."""
    return _BONE_INDEX[(B[parent], B[child])]


def body_height_m(bones_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Standing height (sole to crown) of bone-length sets (..., 18) -> (...,)."""
    b = bones_m
    return (
        ANKLE_HEIGHT_M
        + b[..., bone("r_knee", "r_ankle")]
        + b[..., bone("r_hip", "r_knee")]
        + b[..., bone("pelvis", "neck")]
        + _NOSE_RISE * b[..., bone("neck", "nose")]
        + CROWN_ABOVE_NOSE_M
    )


def sample_bones(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    """Bone lengths (n, 18) metres, ordered as api.joints.BONES, heights within HEIGHT_RANGE_M.

    bone = mean + σ (ρ z + √(1−ρ²) ε) with one size factor z per person and ε per bone (shared by
    left/right), both standard normal clipped to ±2; σ from the reference table, capped at
    MAX_RELATIVE_SIGMA × mean. Rejection sampling keeps heights in range.
    """
    sigma = np.minimum(BONE_SIGMA_M, MAX_RELATIVE_SIGMA * BONE_MEAN_M)
    rho = SIZE_CORRELATION
    out = np.empty((0, len(BONES)))
    while out.shape[0] < n:
        m = 4 * n
        z = np.clip(rng.standard_normal((m, 1)), -2, 2)
        eps = np.clip(rng.standard_normal((m, len(BONES))), -2, 2)
        eps = eps[:, np.minimum(np.arange(len(BONES)), MIRROR_BONE)]
        cand = BONE_MEAN_M + sigma * (rho * z + np.sqrt(1 - rho**2) * eps)
        h = body_height_m(cand)
        keep = (h >= HEIGHT_RANGE_M[0]) & (h <= HEIGHT_RANGE_M[1])
        out = np.concatenate([out, cand[keep]])
    return out[:n]


@dataclass(frozen=True)
class PoseParams:
    """Per-person pose state at one instant, all arrays shape (P,).

    xy_m: (P, 2) pelvis floor position (world); heading_rad: yaw of the body x axis;
    speed_m_s: ground speed; phase_rad: gait phase; sit: 0 standing … 1 seated.
    """

    xy_m: NDArray[np.float64]
    heading_rad: NDArray[np.float64]
    speed_m_s: NDArray[np.float64]
    phase_rad: NDArray[np.float64]
    sit: NDArray[np.float64]


def _dir_xz(angle: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit vectors (..., 3) in the body's sagittal plane, `angle` forward from straight down."""
    out = np.zeros((*angle.shape, 3))
    out[..., 0] = np.sin(angle)
    out[..., 2] = -np.cos(angle)
    return out


def _unit(v: tuple[float, float, float]) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def _lr(parent: str, child: str) -> list[int]:
    """Bone indices [left, right] of a limb bone named with its left joints, e.g. ("l_hip", "l_knee")."""
    r = (parent.replace("l_", "r_"), child.replace("l_", "r_"))
    return [bone(parent, child), bone(*r)]


_THIGH: Final = _lr("l_hip", "l_knee")
_SHIN: Final = _lr("l_knee", "l_ankle")
_PELVIS_HIP: Final = _lr("pelvis", "l_hip")
_NECK_SHOULDER: Final = _lr("neck", "l_shoulder")
_UPPER_ARM: Final = _lr("l_shoulder", "l_elbow")
_FOREARM: Final = _lr("l_elbow", "l_wrist")
_NOSE_EYE: Final = _lr("nose", "l_eye")
_EYE_EAR: Final = _lr("l_eye", "l_ear")
_TORSO: Final = bone("pelvis", "neck")
_NECK_NOSE: Final = bone("neck", "nose")


def _lr_joints(name: str) -> list[int]:
    return [B["l_" + name], B["r_" + name]]


_HIPS, _KNEES, _ANKLES = _lr_joints("hip"), _lr_joints("knee"), _lr_joints("ankle")
_SHOULDERS, _ELBOWS, _WRISTS = _lr_joints("shoulder"), _lr_joints("elbow"), _lr_joints("wrist")
_EYES, _EARS = _lr_joints("eye"), _lr_joints("ear")
_SIDE_Y: Final = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])  # (2, 3) left, right
_MIRROR_Y: Final = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 1.0]])
# Face directions in the body frame (unit): nose from neck, eyes from nose, ears from eyes (left;
# the right side mirrors y).
_NOSE_DIR: Final = _unit((0.35, 0.0, _NOSE_RISE))
_EYE_DIRS: Final = _unit((0.0, 0.55, 0.83)) * _MIRROR_Y
_EAR_DIRS: Final = _unit((-0.75, 0.66, 0.0)) * _MIRROR_Y
SEATED_ARM_RAD: Final = np.deg2rad(20.0)
SEATED_ELBOW_RAD: Final = np.deg2rad(55.0)


def pose_joints(bones_m: NDArray[np.float64], p: PoseParams) -> NDArray[np.float64]:
    """BODY19 joints xyz_world_m (P, 19, 3) for bone lengths (P, 18) and pose state `p`.

    Gait amplitudes scale with speed / NORMAL_SPEED_M_S (capped at 1.2), so a standing person's
    limbs rest. Sitting blends hip and knee flexion to 90° (thighs level, shins vertical) and
    lowers the pelvis so the ankles stay on the floor: seated pelvis height = ankle height + shin.
    Left/right limbs are computed together on an axis of length 2 (left first).
    """
    P = bones_m.shape[0]
    bl = bones_m
    a = np.clip(p.speed_m_s / NORMAL_SPEED_M_S, 0.0, 1.2) * (1.0 - p.sit)
    s = p.sit[:, None]
    leg_phase = p.phase_rad[:, None] + np.array([0.0, np.pi])  # (P, 2): right half a cycle behind
    sin_phase = np.sin(leg_phase)
    # The knee bends in swing (the half cycle where the hip swings forward).
    knee_gait = KNEE_FLEX_RAD * np.maximum(0.0, np.cos(leg_phase)) ** 2
    hip_flex = (1 - s) * (a[:, None] * HIP_SWING_RAD * sin_phase) + s * (0.5 * np.pi)
    knee_flex = (1 - s) * (a[:, None] * knee_gait) + s * (0.5 * np.pi)
    thigh, shin = bl[:, _THIGH], bl[:, _SHIN]
    shin_angle = hip_flex - knee_flex
    drop = thigh * np.cos(hip_flex) + shin * np.cos(shin_angle)  # (P, 2) hip height above ankle

    X = np.empty((P, N_BODY, 3))
    pelvis = np.zeros((P, 3))
    pelvis[:, 2] = ANKLE_HEIGHT_M + drop.max(axis=-1)
    neck = pelvis + bl[:, _TORSO, None] * _dir_xz(np.pi - TORSO_LEAN_RAD * a)
    hip = pelvis[:, None] + bl[:, _PELVIS_HIP, None] * _SIDE_Y
    knee = hip + thigh[..., None] * _dir_xz(hip_flex)
    # Arms swing against the leg of the same side; seated, the forearms rest forward.
    arm = -a[:, None] * ARM_SWING_RAD * sin_phase + s * SEATED_ARM_RAD
    elbow_bend = ELBOW_BASE_RAD * (1 + a[:, None]) + s * SEATED_ELBOW_RAD
    sh = neck[:, None] + bl[:, _NECK_SHOULDER, None] * _SIDE_Y
    el = sh + bl[:, _UPPER_ARM, None] * _dir_xz(arm)
    nose = neck + bl[:, _NECK_NOSE, None] * _NOSE_DIR
    eyes = nose[:, None] + bl[:, _NOSE_EYE, None] * _EYE_DIRS
    X[:, B["pelvis"]] = pelvis
    X[:, B["neck"]] = neck
    X[:, B["nose"]] = nose
    X[:, _HIPS] = hip
    X[:, _KNEES] = knee
    X[:, _ANKLES] = knee + shin[..., None] * _dir_xz(shin_angle)
    X[:, _SHOULDERS] = sh
    X[:, _ELBOWS] = el
    X[:, _WRISTS] = el + bl[:, _FOREARM, None] * _dir_xz(arm + elbow_bend)
    X[:, _EYES] = eyes
    X[:, _EARS] = eyes + bl[:, _EYE_EAR, None] * _EAR_DIRS
    c = np.cos(p.heading_rad)[:, None]
    sn = np.sin(p.heading_rad)[:, None]
    out = np.empty_like(X)
    out[..., 0] = c * X[..., 0] - sn * X[..., 1] + p.xy_m[:, None, 0]
    out[..., 1] = sn * X[..., 0] + c * X[..., 1] + p.xy_m[:, None, 1]
    out[..., 2] = X[..., 2]
    return out


def stride_length_m(bones_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Full gait cycle length (two steps) per person, (P, 18) -> (P,) metres."""
    leg = bones_m[:, bone("r_hip", "r_knee")] + bones_m[:, bone("r_knee", "r_ankle")]
    return STRIDE_PER_LEG_LENGTH * leg
