"""Joint sets: COCO-17 (what sensors send), the 19-joint body model (COCO-17 + neck + pelvis), bones.

Bone statistics are from the reference parameters (../shared/docs/reference-parameters.md, "Bone
lengths for the skeleton factor graph"), metres.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

COCO17: Final = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
    "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
)
N_COCO: Final = 17
J = {name: i for i, name in enumerate(COCO17)}

# Body model = COCO-17 followed by neck (mean of shoulders) and pelvis (mean of hips).
BODY19: Final = (*COCO17, "neck", "pelvis")
N_BODY: Final = 19
NECK: Final = 17
PELVIS: Final = 18
B = {name: i for i, name in enumerate(BODY19)}

# COCO index i takes BODY25 index BODY25_TO_COCO17[i] (OpenPose BODY25 -> COCO-17).
BODY25_TO_COCO17: Final = (0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11)

# Left/right partner of every COCO joint (for swap handling and mirrored statistics).
COCO_FLIP: Final = (0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15)

# (parent, child, mean_m, sigma_m) in body-model indices.
BONES: Final = (
    (B["pelvis"], B["r_hip"], 0.134, 0.033),
    (B["pelvis"], B["l_hip"], 0.134, 0.033),
    (B["r_hip"], B["r_knee"], 0.449, 0.051),
    (B["l_hip"], B["l_knee"], 0.449, 0.051),
    (B["r_knee"], B["r_ankle"], 0.446, 0.051),
    (B["l_knee"], B["l_ankle"], 0.446, 0.051),
    (B["neck"], B["nose"], 0.20, 0.025),
    (B["neck"], B["r_shoulder"], 0.15, 0.042),
    (B["neck"], B["l_shoulder"], 0.15, 0.042),
    (B["r_shoulder"], B["r_elbow"], 0.28, 0.045),
    (B["l_shoulder"], B["l_elbow"], 0.28, 0.045),
    (B["r_elbow"], B["r_wrist"], 0.25, 0.063),
    (B["l_elbow"], B["l_wrist"], 0.25, 0.063),
    (B["pelvis"], B["neck"], 0.50, 0.071),
    (B["nose"], B["r_eye"], 0.05, 0.035),
    (B["nose"], B["l_eye"], 0.05, 0.035),
    (B["r_eye"], B["r_ear"], 0.10, 0.05),
    (B["l_eye"], B["l_ear"], 0.10, 0.05),
)

BONE_PAIRS: Final = np.array([(a, b) for a, b, _, _ in BONES], dtype=np.int64)
BONE_MEAN_M: Final = np.array([m for _, _, m, _ in BONES], dtype=np.float64)
BONE_SIGMA_M: Final = np.array([s for _, _, _, s in BONES], dtype=np.float64)

# Drawing edges for COCO-17 skeletons (2D overlays, dashboard).
COCO_EDGES: Final = (
    (0, 1), (0, 2), (1, 3), (2, 4), (5, 6), (5, 7), (7, 9), (6, 8), (8, 10),
    (5, 11), (6, 12), (11, 12), (11, 13), (13, 15), (12, 14), (14, 16),
)


def coco_to_body(xyz_coco: NDArray[np.float64]) -> NDArray[np.float64]:
    """Append neck and pelvis to COCO-17 joints.

    xyz_coco: shape (..., 17, D) with NaN for missing joints. Returns shape (..., 19, D); neck is the
    mean of the shoulders, pelvis the mean of the hips (NaN when either partner is missing).
    """
    neck = 0.5 * (xyz_coco[..., J["l_shoulder"], :] + xyz_coco[..., J["r_shoulder"], :])
    pelvis = 0.5 * (xyz_coco[..., J["l_hip"], :] + xyz_coco[..., J["r_hip"], :])
    return np.concatenate([xyz_coco, neck[..., None, :], pelvis[..., None, :]], axis=-2)
