"""Where world points land in the 3D view's screenshot, and which pixels there are drawn (not background).

A new browser's view starts where the dashboard frames the cameras (geometry.initial_view);
viser's three.js camera is a pinhole with a vertical field of view over the whole window.
"""

from __future__ import annotations

from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from server.dashboard.geometry import VIEWER_FOV_RAD

# viser's own widgets at 1280×800 (x0, y0, x1, y1): the software-WebGL notice, the GUI panel (with the
# token field and the controls it reaches the bottom), the
# axes gizmo — they carry coloured pixels of their own.
WIDGET_BOXES_PX: Final = ((0, 0, 330, 170), (930, 0, 1280, 800), (0, 730, 80, 800))
# Grid, labels and the floor are grey; drawn cameras and skeletons are saturated colours.
MIN_SATURATION: Final = 80
MIN_VALUE: Final = 60


def project_px(
    xyz_world_m: NDArray[np.float64], eye_m: tuple[float, float, float],
    look_at_m: tuple[float, float, float], width_px: int, height_px: int,
) -> NDArray[np.float64]:
    """Pixel (u, v) of each world point, shape (N, 2), seen from `eye_m` towards `look_at_m`; NaN for
    points behind the eye."""
    eye = np.array(eye_m)
    forward = np.array(look_at_m) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.atleast_2d(xyz_world_m) - eye
    x, y, z = d @ right, d @ up, d @ forward
    t = np.tan(VIEWER_FOV_RAD / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (x / (z * t * width_px / height_px) + 1) / 2 * width_px
        v = (1 - y / (z * t)) / 2 * height_px
    uv = np.stack([u, v], axis=1)
    uv[z <= 0.1] = np.nan
    return uv


def drawn_mask(image_bgr: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """Saturated (non-background) pixels, shape (H, W), with viser's widgets masked out."""
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
    mask = (hsv[..., 1] >= MIN_SATURATION) & (hsv[..., 2] >= MIN_VALUE)
    for x0, y0, x1, y1 in WIDGET_BOXES_PX:
        mask[y0:y1, x0:x1] = False
    return mask


def visible(uv_px: NDArray[np.float64], width_px: int, height_px: int, margin_px: int = 30) -> bool:
    """Whether a pixel is on screen, away from the edges and outside the widget boxes."""
    u, v = uv_px
    on_screen = margin_px <= u < width_px - margin_px and margin_px <= v < height_px - margin_px
    if not (np.isfinite(u) and on_screen):
        return False
    return not any(x0 - margin_px <= u < x1 + margin_px and y0 - margin_px <= v < y1 + margin_px
                   for x0, y0, x1, y1 in WIDGET_BOXES_PX)


def pixels_in_box(mask: NDArray[np.bool_], uv_px: NDArray[np.float64], pad_px: int) -> int:
    """Drawn pixels inside the padded bounding box of the finite points uv_px (N, 2)."""
    uv = uv_px[np.all(np.isfinite(uv_px), axis=1)]
    if not len(uv):
        return 0
    x0, y0 = np.maximum(np.floor(uv.min(axis=0)) - pad_px, 0).astype(int)
    x1, y1 = (np.ceil(uv.max(axis=0)) + pad_px).astype(int)
    return int(mask[y0:y1, x0:x1].sum())
