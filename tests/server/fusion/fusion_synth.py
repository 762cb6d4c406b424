"""Synthetic multi-camera scenes for the fusion tests: cameras on a ring looking at the centre,
walking persons with swinging limbs, and the percepts a sensor would send for them."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel, Intrinsics
from api.joints import N_COCO, B
from api.messages import Percepts, PersonPercept
from server.fusion.types import Frameset, View

W_PX, H_PX = 1032, 776
DISTORTION = [-0.12, 0.03, 0.001, -0.0005, 0.0]


def ring_cameras(n: int, radius_m: float = 5.0, height_m: float = 2.5, distortion: bool = True,
                 ) -> dict[str, CameraModel]:
    """n cameras on a circle (world z-up) looking at (0, 0, 1)."""
    intr = Intrinsics(K=[[800.0, 0, 516], [0, 800.0, 388], [0, 0, 1]],
                      distortion=DISTORTION if distortion else [], width_px=W_PX, height_px=H_PX)
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        c = np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m])
        z = np.array([0.0, 0.0, 1.0]) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = c
        cams[f"cam{i:02d}"] = CameraModel(intr, T)
    return cams


def standing_body(scale: float = 1.0) -> NDArray[np.float64]:
    """Body-model joints (19, 3) of a person facing +x at the origin, feet on z = 0."""
    p = np.zeros((19, 3))
    s = scale

    def put(name: str, x: float, y: float, z: float) -> None:
        p[B[name]] = [x * s, y * s, z * s]

    put("pelvis", 0, 0, 0.95)
    put("l_hip", 0, 0.13, 0.95)
    put("r_hip", 0, -0.13, 0.95)
    put("l_knee", 0.02, 0.13, 0.50)
    put("r_knee", 0.02, -0.13, 0.50)
    put("l_ankle", 0, 0.13, 0.06)
    put("r_ankle", 0, -0.13, 0.06)
    put("neck", 0, 0, 1.45)
    put("l_shoulder", 0, 0.15, 1.45)
    put("r_shoulder", 0, -0.15, 1.45)
    put("l_elbow", 0, 0.18, 1.17)
    put("r_elbow", 0, -0.18, 1.17)
    put("l_wrist", 0.05, 0.19, 0.93)
    put("r_wrist", 0.05, -0.19, 0.93)
    put("nose", 0.08, 0, 1.62)
    put("l_eye", 0.07, 0.035, 1.66)
    put("r_eye", 0.07, -0.035, 1.66)
    put("l_ear", 0.0, 0.08, 1.64)
    put("r_ear", 0.0, -0.08, 1.64)
    return p


def posed_body(t: float, start: NDArray[np.float64], velocity: NDArray[np.float64], scale: float = 1.0,
               phase: float = 0.0) -> NDArray[np.float64]:
    """A walker at time t: straight line from `start` (x, y) with `velocity` (vx, vy), limbs swinging."""
    body = standing_body(scale)
    swing = 0.25 * np.sin(2 * np.pi * 1.0 * t + phase)
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        body[B[f"{side}_wrist"], 0] += sgn * swing * scale
        body[B[f"{side}_elbow"], 0] += 0.5 * sgn * swing * scale
        body[B[f"{side}_ankle"], 0] -= sgn * swing * scale
        body[B[f"{side}_knee"], 0] -= 0.5 * sgn * swing * scale
    yaw = np.arctan2(velocity[1], velocity[0]) if np.linalg.norm(velocity) > 0 else 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pos = np.array([*(start + velocity * t), 0.0])
    return body @ R.T + pos


def percepts_for(
    cam: CameraModel, bodies_coco: NDArray[np.float64], t: float, frame: int, rng: np.random.Generator,
    noise_px: float = 1.0, dropout: float = 0.0, depth: bool = False,
) -> Percepts:
    """What a sensor sends for persons (P, 17, 3): noisy pixels, confidence, isotropic covariance."""
    persons = []
    for X in bodies_coco:
        uv = cam.project(X)
        ok = np.isfinite(uv[:, 0]) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width_px) \
            & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height_px)
        if ok.sum() < 5:
            continue
        uv = np.where(ok[:, None], uv + rng.normal(0, noise_px, uv.shape), 0.0)
        conf = np.where(ok & (rng.random(N_COCO) >= dropout), 0.9, 0.0)
        var = max(noise_px, 0.1) ** 2
        cov = np.tile([var, 0.0, var], (N_COCO, 1))
        box = [float(uv[ok, 0].min()), float(uv[ok, 1].min()), float(uv[ok, 0].max()), float(uv[ok, 1].max())]
        d = cam.world_to_camera(X)[:, 2] if depth else None
        persons.append(PersonPercept(
            box_px=box, score=0.9, uv_px=uv.tolist(), confidence=conf.tolist(), cov_px2=cov.tolist(),
            depth_m=np.where(ok, d, 0.0).tolist() if d is not None else None,
            depth_sigma_m=np.where(ok, 0.05, 0.0).tolist() if d is not None else None))
    rng.shuffle(persons)  # type: ignore[arg-type]
    return Percepts(frame_index=frame, capture_time_s=t, persons=persons)


def frameset_for(
    cams: dict[str, CameraModel], bodies_coco: NDArray[np.float64], t: float, frame: int,
    rng: np.random.Generator, **kw: float,
) -> Frameset:
    views = {sid: View(sid, percepts_for(cam, bodies_coco, t, frame, rng, **kw), t)
             for sid, cam in cams.items()}
    return Frameset(frameset_id=frame, capture_time_s=t, views=views)


def walkers(n: int, seed: int = 0) -> list[tuple[NDArray[np.float64], NDArray[np.float64], float, float]]:
    """n walkers (start, velocity, scale, phase) crossing the space around the origin."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = 2 * np.pi * i / max(n, 1)
        start = np.array([1.8 * np.cos(a), 1.8 * np.sin(a)])
        vel = -start / np.linalg.norm(start) * rng.uniform(0.6, 1.0) + rng.normal(0, 0.1, 2)
        out.append((start, vel / 2.0, float(rng.uniform(0.9, 1.1)), float(rng.uniform(0, 6.28))))
    return out


def scene_bodies(ws: list[tuple[NDArray[np.float64], NDArray[np.float64], float, float]],
                 t: float) -> NDArray[np.float64]:
    """Body joints (P, 19, 3) of the walkers at time t."""
    return np.stack([posed_body(t, s, v, sc, ph) for s, v, sc, ph in ws])
