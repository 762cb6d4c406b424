"""The 3D view in a real browser with the demo running: cameras and skeletons where the scene puts them,
and fusion time with and without a connected browser."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import Demo, run_browser
from screen import drawn_mask, pixels_in_box, project_px, visible

from server.dashboard.geometry import initial_view, joints_array

pytestmark = pytest.mark.e2e

WIDTH_PX, HEIGHT_PX = 1280, 800
# A frustum drawn 0.3 m deep at 5-9 m covers ~150-600 px; a skeleton ~400-1500 px.
MIN_CAMERA_PIXELS = 60
MIN_PERSON_PIXELS = 100
# Persons walk ~1 m/s: between the scene read and the screenshot they move a few tens of pixels.
PERSON_PAD_PX = 40
CAMERA_PAD_PX = 30
MEASURE_S = 15.0


def test_screenshot_shows_cameras_and_skeletons_where_the_scene_has_them(demo: Demo, artifacts: Path) -> None:
    shot = artifacts / "viewer.png"
    cameras = demo.get("/api/v1/cameras").json()
    result = run_browser("viewer", {"url": demo.viewer_url, "shot": str(shot), "settle_ms": 8000})
    # Read right after the screenshot (the browser waits seconds before it), so persons moved little.
    after = demo.get("/api/v1/scene").json()
    assert result["ok"], result.get("error")
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (HEIGHT_PX, WIDTH_PX)
    mask = drawn_mask(image)

    centres = np.array([np.array(c["extrinsics"]["T_world_camera"])[:3, 3]
                        for c in sorted(cameras, key=lambda c: c["sensor_id"])])
    eye, look_at = initial_view(centres)
    camera_uv = project_px(centres, eye, look_at, WIDTH_PX, HEIGHT_PX)
    in_view = [uv for uv in camera_uv if visible(uv, WIDTH_PX, HEIGHT_PX)]
    assert len(in_view) >= len(cameras) - 1, "the initial view should frame the cameras"
    for uv in in_view:
        assert pixels_in_box(mask, uv[None], CAMERA_PAD_PX) >= MIN_CAMERA_PIXELS, f"no camera drawn at {uv}"

    checked = 0
    for person in after["persons"]:
        track_id = person["track_id"]
        uv = project_px(joints_array(person["joints_xyz_m"]), eye, look_at, WIDTH_PX, HEIGHT_PX)
        finite = uv[np.all(np.isfinite(uv), axis=1)]
        if not len(finite) or not all(visible(p, WIDTH_PX, HEIGHT_PX, margin_px=5) for p in finite):
            continue
        checked += 1
        assert pixels_in_box(mask, uv, PERSON_PAD_PX) >= MIN_PERSON_PIXELS, f"track {track_id} not drawn"
    assert checked, "no person fully in view; the check would be empty"

    # Negative control: an empty patch of floor near the bottom left has no drawn pixels.
    assert mask[600:720, 100:300].sum() == 0


def fusion_totals(demo: Demo) -> tuple[float, float]:
    text = demo.get("/metrics").text
    total_s = float(re.search(r"^smartedge_fusion_seconds_sum (\S+)$", text, re.M).group(1))
    count = float(re.search(r"^smartedge_fusion_seconds_count (\S+)$", text, re.M).group(1))
    return total_s, count


def mean_fusion_ms(demo: Demo, during: float, hold: dict[str, object] | None) -> tuple[float, int]:
    s0, n0 = fusion_totals(demo)
    if hold is None:
        time.sleep(during)
    else:
        result = run_browser("hold", hold)
        assert result["ok"], result.get("error")
    s1, n1 = fusion_totals(demo)
    assert n1 > n0, "fusion stopped"
    return 1e3 * (s1 - s0) / (n1 - n0), int(n1 - n0)


def test_fusion_time_with_and_without_a_browser(demo: Demo, artifacts: Path) -> None:
    """Reported, not gated: on a shared 2-core box the browser's software WebGL competes for CPU."""
    without_ms, n_without = mean_fusion_ms(demo, MEASURE_S, None)
    with_ms, n_with = mean_fusion_ms(demo, MEASURE_S, {"url": demo.viewer_url, "hold_ms": MEASURE_S * 1e3})
    viewer_line = r'^smartedge_websocket_connections\{kind="viewer"\} (\S+)$'
    viewers = re.search(viewer_line, demo.get("/metrics").text, re.M)
    summary = {"without_browser_ms": round(without_ms, 2), "framesets_without": n_without,
               "with_browser_ms": round(with_ms, 2), "framesets_with": n_with,
               "viewers_after": float(viewers.group(1)) if viewers else None}
    (artifacts / "fusion-time.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"fusion time: {summary}")
    assert n_with > 0.5 * n_without, "fusion rate collapsed while a browser watched"
