"""The 3D view in a real browser with the demo running: cameras and skeletons where the scene puts them,
and fusion time with and without a connected browser."""

from __future__ import annotations

import json
import os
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
    # The scene is read by the browser script the moment its screenshot is taken, so persons moved little
    # and none has appeared since.
    result = run_browser("viewer", {"url": demo.viewer_url, "shot": str(shot), "settle_ms": 8000,
                                    "scene_url": demo.console_url.rstrip("/") + "/api/v1/scene",
                                    "token": demo.admin_token})
    assert result["ok"], result.get("error")
    scene = result["scene"]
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
    for person in scene["persons"]:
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


def metric(text: str, name: str) -> float:
    found = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    assert found, f"{name} missing from /metrics"
    return float(found.group(1))


def machine_busy_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, all cores (/proc/stat)."""
    fields = [float(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    hz = os.sysconf("SC_CLK_TCK")
    return (sum(fields) - idle) / hz, sum(fields) / hz


def totals(demo: Demo) -> dict[str, float]:
    text = demo.get("/metrics").text
    busy_s, all_s = machine_busy_s()
    return {"wall_s": time.monotonic(), "fusion_s": metric(text, "smartedge_fusion_seconds_sum"),
            "framesets": metric(text, "smartedge_fusion_seconds_count"),
            "pipeline_cpu_s": metric(text, 'smartedge_thread_cpu_seconds_total{thread="pipeline"}'),
            "feeder_cpu_s": metric(text, 'smartedge_thread_cpu_seconds_total{thread="dashboard-feeder"}'),
            "backend_cpu_s": metric(text, "process_cpu_seconds_total"),
            "machine_busy_s": busy_s, "machine_s": all_s}


def measure(demo: Demo, during: float, hold: dict[str, object] | None) -> dict[str, float]:
    """One window of the running demo (same sensors, persons and rate each time): fusion wall time per
    frameset, the pipeline thread's CPU time per frameset, and who used the CPU."""
    t0 = totals(demo)
    if hold is None:
        time.sleep(during)
    else:
        result = run_browser("hold", hold)
        assert result["ok"], result.get("error")
    t1 = totals(demo)
    d = {k: t1[k] - t0[k] for k in t0}
    assert d["framesets"] > 0, "fusion stopped"
    return {"framesets": int(d["framesets"]), "wall_s": round(d["wall_s"], 1),
            "fusion_wall_ms": round(1e3 * d["fusion_s"] / d["framesets"], 2),
            "pipeline_cpu_ms": round(1e3 * d["pipeline_cpu_s"] / d["framesets"], 2),
            "feeder_cpu_cores": round(d["feeder_cpu_s"] / d["wall_s"], 3),
            "backend_cpu_cores": round(d["backend_cpu_s"] / d["wall_s"], 2),
            "machine_busy_cores": round(d["machine_busy_s"] / d["wall_s"], 2),
            "machine_cores": round(d["machine_s"] / d["wall_s"], 1)}


def test_fusion_time_with_and_without_a_browser(demo: Demo, artifacts: Path) -> None:
    """Reported, not gated on speed: on a small shared box the browser's software WebGL competes for
    the CPU. Fusion wall time per frameset against the pipeline thread's CPU time per frameset tells
    the two apart: the fusion work is the same, waiting for a core (or the GIL) is what grows."""
    without = measure(demo, MEASURE_S, None)
    with_browser = measure(demo, MEASURE_S, {"url": demo.viewer_url, "hold_ms": MEASURE_S * 1e3})
    summary = {"without_browser": without, "with_browser": with_browser}
    (artifacts / "fusion-time.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"fusion time: {summary}")
    assert with_browser["framesets"] > 0.5 * without["framesets"], "fusion rate collapsed while a browser watched"
    # The browser's tab is not the backend: the backend's own CPU must not be what doubled.
    assert with_browser["pipeline_cpu_ms"] < 2 * without["pipeline_cpu_ms"] + 1.0
