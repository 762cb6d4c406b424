"""Camera model: intrinsics (K, radial-tangential distortion, resolution) and extrinsics.

Conventions: OpenCV pinhole, +Z forward, +X right, +Y down. `T_world_camera` maps camera-frame
points to the world frame (x_world = R @ x_cam + t); `T_camera_world` is its inverse. Pixels `uv_px`
have their origin at the centre of the top-left pixel. Distortion is OpenCV's plumb-bob /
radial-tangential (k1, k2, p1, p2[, k3]).
"""

from __future__ import annotations

from typing import Annotated, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Float = Annotated[float, Field(allow_inf_nan=False)]


class Intrinsics(BaseModel):
    """Pinhole intrinsics with OpenCV distortion, for images of `width_px` × `height_px`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    K: Annotated[list[list[Float]], Field(description="3×3 camera matrix, row-major, pixels")]
    distortion_model: Literal["radtan"] = "radtan"
    distortion: Annotated[
        list[Float], Field(default_factory=list, max_length=8, description="k1, k2, p1, p2[, k3]")
    ]
    width_px: Annotated[int, Field(gt=0, le=16384)]
    height_px: Annotated[int, Field(gt=0, le=16384)]

    @field_validator("K")
    @classmethod
    def _k_is_3x3(cls, v: list[list[float]]) -> list[list[float]]:
        if len(v) != 3 or any(len(r) != 3 for r in v):
            raise ValueError("K must be 3×3")
        if v[0][0] <= 0 or v[1][1] <= 0:
            raise ValueError("K focal lengths must be positive")
        return v

    @field_validator("distortion")
    @classmethod
    def _radtan_only(cls, v: list[float]) -> list[float]:
        # up to 8 entries for files that pad OpenCV's 5-coefficient model, but nothing is dropped silently
        if any(c != 0 for c in v[5:]):
            raise ValueError("distortion: only radtan k1, k2, p1, p2[, k3] is supported; coefficients past "
                             "the fifth (OpenCV's rational model) must be 0")
        return v

    def K_matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.K, dtype=np.float64)

    def dist_coeffs(self) -> NDArray[np.float64]:
        d = np.zeros(5, dtype=np.float64)
        d[: len(self.distortion)] = self.distortion[:5]
        return d

    def scaled_to(self, width_px: int, height_px: int) -> Intrinsics:
        """The same lens at another streamed resolution (K scaled, distortion unchanged)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        K = self.K_matrix()
        K[0] *= sx
        K[1] *= sy
        return Intrinsics(
            K=K.tolist(), distortion=list(self.distortion), width_px=width_px, height_px=height_px
        )


class Extrinsics(BaseModel):
    """Camera pose as T_world_camera (4×4, row-major, metres)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    T_world_camera: Annotated[list[list[Float]], Field(description="4×4 rigid transform, row-major")]

    @model_validator(mode="after")
    def _rigid(self) -> Extrinsics:
        T = np.asarray(self.T_world_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError("T_world_camera must be 4×4")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise ValueError("T_world_camera rotation is not orthonormal")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("T_world_camera last row must be 0 0 0 1")
        return self

    def matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.T_world_camera, dtype=np.float64)

    @classmethod
    def from_matrix(cls, T_world_camera: NDArray[np.float64]) -> Extrinsics:
        T = np.asarray(T_world_camera, dtype=np.float64).copy()
        U, _, Vt = np.linalg.svd(T[:3, :3])  # re-orthonormalise float noise
        T[:3, :3] = U @ Vt
        return cls(T_world_camera=T.tolist())


class CameraModel:
    """Numeric camera used by the maths on both sides: intrinsics + pose as numpy arrays."""

    def __init__(self, intrinsics: Intrinsics, T_world_camera: NDArray[np.float64]) -> None:
        self.intrinsics = intrinsics
        self.K = intrinsics.K_matrix()
        self.dist = intrinsics.dist_coeffs()
        self.has_distortion = bool(np.any(self.dist != 0))
        self.T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
        self.T_camera_world = invert_rigid(self.T_world_camera)
        self.R_cw = self.T_camera_world[:3, :3]
        self.t_cw = self.T_camera_world[:3, 3]
        self.center_world_m = self.T_world_camera[:3, 3].copy()
        # P maps homogeneous world points to normalised (undistorted) image coordinates.
        self.P_norm = self.T_camera_world[:3, :]
        self.width_px = intrinsics.width_px
        self.height_px = intrinsics.height_px

    def world_to_camera(self, xyz_world_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """xyz_world_m: (..., 3) -> (..., 3) in the camera frame."""
        return xyz_world_m @ self.R_cw.T + self.t_cw

    def project(self, xyz_world_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """World points (..., 3) -> distorted pixels (..., 2). Points behind the camera give NaN."""
        xyz_cam = self.world_to_camera(np.asarray(xyz_world_m, dtype=np.float64))
        return self.project_camera(xyz_cam)

    def project_camera(self, xyz_cam_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Camera-frame points (..., 3) -> distorted pixels (..., 2); NaN where z ≤ 1 cm."""
        z = xyz_cam_m[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = xyz_cam_m[..., :2] / z[..., None]
        xn = np.where((z > 0.01)[..., None], xn, np.nan)
        return self.normalised_to_pixels(distort_normalised(xn, self.dist) if self.has_distortion else xn)

    def normalised_to_pixels(self, xy_norm: NDArray[np.float64]) -> NDArray[np.float64]:
        K = self.K
        u = K[0, 0] * xy_norm[..., 0] + K[0, 1] * xy_norm[..., 1] + K[0, 2]
        v = K[1, 1] * xy_norm[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def undistort_to_normalised(self, uv_px: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distorted pixels (..., 2) -> undistorted normalised coordinates (..., 2) (OpenCV)."""
        uv = np.asarray(uv_px, dtype=np.float64)
        flat = uv.reshape(-1, 1, 2)
        if flat.shape[0] == 0:
            return uv.copy()
        if self.has_distortion:
            # OpenCV's default 5 iterations leave ~0.1 px error at the image corners of wide
            # lenses; the criteria overload iterates to convergence.
            out = cv2.undistortPoints(
                flat, self.K, self.dist, None, None,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10),
            )
        else:
            Kinv = np.linalg.inv(self.K)
            h = np.concatenate([flat[:, 0, :], np.ones((flat.shape[0], 1))], axis=1) @ Kinv.T
            out = h[:, None, :2]
        return out.reshape(uv.shape)

    def rays_world(self, uv_px: NDArray[np.float64]) -> NDArray[np.float64]:
        """Unit viewing rays in the world frame for pixels (..., 2) -> (..., 3)."""
        xn = self.undistort_to_normalised(uv_px)
        d_cam = np.concatenate([xn, np.ones((*xn.shape[:-1], 1))], axis=-1)
        d_world = d_cam @ self.T_world_camera[:3, :3].T
        return d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)


def distort_normalised(xy: NDArray[np.float64], dist: NDArray[np.float64]) -> NDArray[np.float64]:
    """Apply radial-tangential distortion (k1, k2, p1, p2, k3) to normalised coordinates (..., 2)."""
    k1, k2, p1, p2, k3 = dist[:5]
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def invert_rigid(T: NDArray[np.float64]) -> NDArray[np.float64]:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out
