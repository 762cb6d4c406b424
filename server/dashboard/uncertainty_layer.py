"""Joint uncertainty: one sphere per known joint of every fused person, radius = k·σ.

Drawn as a single batched mesh (one node for all persons) and only while its layer is shown, so the
default view pays nothing for it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
import viser
from numpy.typing import NDArray

from api.rest import Person3D
from server.dashboard.geometry import joints_array
from server.dashboard.palette import track_rgb

# Spheres of radius 2σ (σ is sqrt of the largest covariance eigenvalue): a joint lies inside its
# sphere in ~74 % of cases for an isotropic 3D Gaussian, so a wrong sphere stands out.
SIGMA_SCALE: Final = 2.0
# Joints with a tiny σ would vanish; with an unknown σ (older fusers) they are drawn at this radius.
MIN_RADIUS_M: Final = 0.01
OPACITY: Final = 0.35

_PHI: Final = (1.0 + 5.0**0.5) / 2.0
_ICO_VERTICES: Final = np.array(
    [(-1, _PHI, 0), (1, _PHI, 0), (-1, -_PHI, 0), (1, -_PHI, 0), (0, -1, _PHI), (0, 1, _PHI),
     (0, -1, -_PHI), (0, 1, -_PHI), (_PHI, 0, -1), (_PHI, 0, 1), (-_PHI, 0, -1), (-_PHI, 0, 1)],
    dtype=np.float64,
)
ICOSAHEDRON_VERTICES: Final = (_ICO_VERTICES / np.linalg.norm(_ICO_VERTICES, axis=1, keepdims=True)).astype(
    np.float32)
"""Unit icosahedron, shape (12, 3)."""
ICOSAHEDRON_FACES: Final = np.array(
    [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
     (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
     (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)], dtype=np.int32)
"""Faces of the unit icosahedron, shape (20, 3), counter-clockwise seen from outside."""


def joint_spheres(
    persons: Sequence[Person3D],
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.uint8]]:
    """(centres_world_m (K, 3), radii_m (K,), rgb (K, 3)) for every known joint of every person."""
    centres, radii, colours = [], [], []
    for p in persons:
        xyz = joints_array(p.joints_xyz_m)
        sigma = np.full(len(xyz), np.nan)
        given = np.array([np.nan if s is None else s for s in p.joint_sigma_m[: len(xyz)]], dtype=np.float64)
        sigma[: len(given)] = given
        known = np.all(np.isfinite(xyz), axis=1)
        r = np.where(np.isfinite(sigma), SIGMA_SCALE * sigma, MIN_RADIUS_M)
        centres.append(xyz[known])
        radii.append(np.maximum(r[known], MIN_RADIUS_M))
        colours.append(np.tile(np.array(track_rgb(p.track_id), dtype=np.uint8), (int(known.sum()), 1)))
    if not centres:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8)
    return (np.concatenate(centres).astype(np.float32), np.concatenate(radii).astype(np.float32),
            np.concatenate(colours))


class UncertaintyLayer:
    """Owns `root` and one batched-mesh child, rebuilt when the number of spheres changes."""

    def __init__(self, scene: viser.SceneApi, root: str = "/uncertainty", visible: bool = False) -> None:
        self._scene = scene
        self.root = root
        self.frame = scene.add_frame(root, show_axes=False, visible=visible)
        self.handle: viser.BatchedMeshHandle | None = None

    def update(self, persons: Sequence[Person3D]) -> None:
        if not self.frame.visible:
            return  # nothing to draw for a hidden layer; the next update after showing it catches up
        centres, radii, rgb = joint_spheres(persons)
        if self.handle is not None and len(self.handle.batched_positions) == len(centres) and len(centres):
            self.handle.batched_positions = centres
            self.handle.batched_scales = radii
            self.handle.batched_colors = rgb
            return
        if self.handle is not None:
            self.handle.remove()
            self.handle = None
        if len(centres):
            wxyzs = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (len(centres), 1))
            self.handle = self._scene.add_batched_meshes_simple(
                f"{self.root}/joints", ICOSAHEDRON_VERTICES, ICOSAHEDRON_FACES, wxyzs, centres,
                batched_scales=radii, batched_colors=rgb, opacity=OPACITY, flat_shading=True,
                cast_shadow=False, receive_shadow=False,
            )
