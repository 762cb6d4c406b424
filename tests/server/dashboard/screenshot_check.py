"""By-hand check (not collected by pytest): render the dashboard in headless Chromium and look at it.

    .venv/bin/python tests/server/dashboard/screenshot_check.py [--out /tmp/dash.png] [--port 0]

Starts the dashboard with a synthetic scene (4 cameras: live, stale, error, offline; 2 walking
persons fed at 15 Hz through the DashboardFeeder), takes a screenshot with
/usr/bin/chromium --headless (WebGL in software), and counts the pixels drawn in each status colour
and each track colour. Exits 1 when cameras or skeletons are missing. Open the PNG to look yourself.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from server.dashboard import Dashboard, DashboardFeeder
from server.dashboard.palette import STATUS_RGB, track_rgb
from server.dashboard.synthetic import ring_cameras, walking_scene

CHROMIUM = "/usr/bin/chromium"
STATUSES = {"cam0": "live", "cam1": "stale", "cam2": "error", "cam3": "offline"}
# Tracks whose palette colours (blue, purple) are far from every status colour, so counts don't mix.
TRACK_IDS = (0, 4)
# Lines are antialiased and lit (brighter or darker than their RGB), so pixels are matched by hue:
# within this many OpenCV hue units (2° each) and saturated enough not to be grid or text.
HUE_TOLERANCE = 8
MIN_SATURATION = 80
# A skeleton or frustum covers ~500-1100 px at the default view, a 2 s trail ~100 px.
MIN_PIXELS = 300


def chromium_command(url: str, out: Path, profile_dir: str, budget_ms: int) -> list[str]:
    return [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile_dir}",
        f"--virtual-time-budget={budget_ms}", "--window-size=1280,800", f"--screenshot={out}", url,
    ]


# Screen regions of viser's own widgets at 1280×800 (x0, y0, x1, y1): the software-WebGL notice,
# the GUI panel and the axes gizmo carry orange, green and red pixels of their own.
WIDGET_BOXES_PX = ((0, 0, 330, 170), (930, 0, 1280, 380), (0, 730, 80, 800))


def colour_pixels(image_bgr: np.ndarray, rgb: tuple[int, int, int]) -> int:
    """Pixels of the 3D view (widgets masked) with the hue of `rgb` (a saturated colour)."""
    target_hue = int(cv2.cvtColor(np.array([[rgb[::-1]]], dtype=np.uint8), cv2.COLOR_BGR2HSV)[0, 0, 0])
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV).astype(np.int64)
    hue_distance = np.abs(hsv[..., 0] - target_hue)
    hue_distance = np.minimum(hue_distance, 180 - hue_distance)  # hue is circular
    close = (hue_distance <= HUE_TOLERANCE) & (hsv[..., 1] >= MIN_SATURATION) & (hsv[..., 2] >= 60)
    for x0, y0, x1, y1 in WIDGET_BOXES_PX:
        close[y0:y1, x0:x1] = False
    return int(close.sum())


def feed(feeder: DashboardFeeder, stop: threading.Event) -> None:
    cameras = ring_cameras(len(STATUSES))
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        feeder.submit(cameras, walking_scene(k, time.monotonic() - t0, TRACK_IDS), STATUSES)
        k += 1
        stop.wait(1 / 30)  # the fusion rate; the feeder throttles to 15 Hz


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/dash.png"))
    parser.add_argument("--port", type=int, default=0)
    # With 15 s of virtual time the live-fed page is sometimes caught mid fade-in (pale colours).
    parser.add_argument("--hide", choices=("cameras", "skeletons", "trails"), action="append", default=[],
                        help="hide a layer first (a negative control: hiding cameras or skeletons must fail)")
    parser.add_argument("--budget-ms", type=int, default=30000, help="Chromium --virtual-time-budget")
    args = parser.parse_args()
    if shutil.which(CHROMIUM) is None:
        print(f"{CHROMIUM} missing: apt-get update && apt-get install -y chromium", file=sys.stderr)
        return 2

    dashboard = Dashboard(host="127.0.0.1", port=args.port)
    dashboard.start()
    for layer in args.hide:
        dashboard.panel.show_layer(layer, False)
    feeder = DashboardFeeder(dashboard, max_rate_hz=15.0)
    feeder.start()
    stop = threading.Event()
    feeding = threading.Thread(target=feed, args=(feeder, stop), daemon=True)
    feeding.start()
    try:
        time.sleep(1.0)  # let trails grow
        with tempfile.TemporaryDirectory() as profile_dir:
            command = chromium_command(dashboard.url, args.out, profile_dir, args.budget_ms)
            print(" ".join(command))
            subprocess.run(command, check=True, timeout=120, capture_output=True)
    finally:
        stop.set()
        feeding.join()
        feeder.stop()
        dashboard.stop()

    image = cv2.imread(str(args.out))
    if image is None:
        print(f"no screenshot at {args.out}", file=sys.stderr)
        return 1
    counts = {f"camera {s}": colour_pixels(image, STATUS_RGB[s]) for s in ("live", "stale", "error")}
    counts |= {f"track {t}": colour_pixels(image, track_rgb(t)) for t in TRACK_IDS}
    for name, n in counts.items():
        print(f"{name:>14}: {n} px")
    missing = [name for name, n in counts.items() if n < MIN_PIXELS]
    print(f"screenshot: {args.out} ({image.shape[1]}×{image.shape[0]})")
    if missing:
        print(f"not visible: {', '.join(missing)}", file=sys.stderr)
        return 1
    print("cameras and skeletons visible")
    return 0


if __name__ == "__main__":
    sys.exit(main())
