"""The indoor class set shared by the edge (semantic clouds) and the backend (semantic voxel map).

Indices are part of the contract: a `SemanticCloud` carries class ids into `INDOOR_CLASSES`, the
map stores one log-probability per class in this order. Append new classes at the end only.
"""

from __future__ import annotations

from typing import Final

INDOOR_CLASSES: Final[tuple[str, ...]] = (
    "floor",
    "wall",
    "ceiling",
    "table",
    "chair",
    "screen",
    "shelf",
    "door",
    "cabinet",
    "pillar",
    "person",
    "clutter",  # anything static that is none of the above
)
N_CLASSES: Final = len(INDOOR_CLASSES)
CLASS_ID: Final[dict[str, int]] = {name: i for i, name in enumerate(INDOOR_CLASSES)}
FLOOR: Final = CLASS_ID["floor"]
WALL: Final = CLASS_ID["wall"]
CEILING: Final = CLASS_ID["ceiling"]
TABLE: Final = CLASS_ID["table"]
CHAIR: Final = CLASS_ID["chair"]
SHELF: Final = CLASS_ID["shelf"]
PERSON: Final = CLASS_ID["person"]  # people are skeletons: the map never stores this class
# Per point, a semantic cloud carries this many most likely classes; the rest of the probability
# mass is spread evenly over the other classes (maximum entropy).
TOP_K_CLASSES: Final = 3

# RGB per class (0–255) for exports and the 3D view.
CLASS_COLORS: Final[tuple[tuple[int, int, int], ...]] = (
    (140, 140, 140), (200, 190, 170), (230, 230, 230), (160, 100, 40), (220, 120, 30), (40, 40, 60),
    (120, 80, 160), (150, 110, 70), (90, 130, 150), (170, 170, 120), (230, 60, 60), (100, 170, 100),
)
