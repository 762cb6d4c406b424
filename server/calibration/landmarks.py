"""3D joints of person hypotheses by weighted DLT with the current camera estimate (the fusion
stage's DLT rows and weights, server/fusion/triangulate.py)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.calibration.lie import invert
from server.fusion.triangulate import MIN_VIEWS, dlt_rows, normal_terms


def projection_matrices(T_world_camera: NDArray[np.float64]) -> NDArray[np.float64]:
    """(C, 4, 4) poses -> (C, 3, 4) world → normalised projection matrices."""
    return invert(T_world_camera)[:, :3, :]


def triangulate(
    xn: NDArray[np.float64], conf: NDArray[np.float64], P: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Joints of H hypotheses seen by up to C cameras.

    xn: (H, C, J, 2) normalised keypoints; conf: (H, C, J), 0 = no observation; P: (C, 3, 4).
    Returns xyz_world_m (H, J, 3), NaN where fewer than MIN_VIEWS cameras see the joint.
    """
    M, r = normal_terms(dlt_rows(xn, P), conf)
    M, r = M.sum(axis=1), r.sum(axis=1)
    ok = (conf > 0).sum(axis=1) >= MIN_VIEWS
    M = np.where(ok[..., None, None], M, np.eye(3))
    X = np.linalg.solve(M, r[..., None])[..., 0]
    return np.where(ok[..., None], X, np.nan)


def reprojection_norm(
    xyz_world_m: NDArray[np.float64], xn: NDArray[np.float64], P: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Normalised-coordinate reprojection error (H, C, J) of points (H, J, 3) against xn (H, C, J, 2)."""
    pc = np.einsum("cab,hjb->hcja", P[:, :, :3], xyz_world_m) + P[None, :, None, :, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.where(pc[..., 2:3] > 0.01, pc[..., :2] / pc[..., 2:3], np.nan)
    return np.linalg.norm(proj - xn, axis=-1)

