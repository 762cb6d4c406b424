"""`smartedge bench edge`: per-stage latency and frames/s of the image perception on this CPU.

Frames are JPEG-encoded 1280×720 scenes with 1, 3 or 6 copies of a real photo (tests/data
astronaut.jpg, see `scene`); each is decoded, then runs the real pipeline with the detector once per second of
simulated 30 Hz capture time (reference parameters, "detector rate"). One onnxruntime thread by
default (one core, like a sensor). Prints a table and a last line of JSON with `pose_ms_per_crop`,
`detector_ms`, `fps` ({"1", "3", "6"}) and `bytes_per_person_frame` (msgpack Percepts on the wire),
plus `persons_found`, `fps_cpu` (frames/s from process CPU time per frame), `pose_cpu_ms_per_crop`
and `detector_cpu_ms` (the model stages' thread CPU time): wall-clock figures on a shared machine
include the other processes' turns on the cores.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from api.codec import encode
from api.messages import Encoding, Percepts
from edge_client.perception.image_pipeline import ImagePerception, ImagePipelineSettings
from edge_client.sources.base import SourceFrame

PHOTO = Path(__file__).resolve().parents[2] / "tests" / "data" / "astronaut.jpg"
FRAME_W, FRAME_H = 1280, 720
RATE_HZ = 30.0
CELL_FILL = 0.9


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=60, help="frames per person count (default 60)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print only the JSON summary")


def scene(n_persons: int, fill: float = CELL_FILL) -> NDArray[np.uint8]:
    """A 1280×720 BGR frame with n copies of the photo on a grid of up to 3 per row.

    Each copy is centred in its grid cell at `fill` of the cell's shorter side, so neighbours are
    separated by background as people in a room are. (Copies butted edge to edge put one
    portrait's torso straight into the next row's head, which a full-body detector reads as one
    upside-down person: measured, 2 of 6 found.)
    """
    photo = cv2.imread(str(PHOTO))
    cols = min(n_persons, 3)
    rows = -(-n_persons // 3)
    cw, ch = FRAME_W // cols, FRAME_H // rows
    side = int(min(cw, ch) * fill)
    tile = cv2.resize(photo, (side, side), interpolation=cv2.INTER_AREA)
    frame = np.full((FRAME_H, FRAME_W, 3), 90, np.uint8)
    for k in range(n_persons):
        r, c = divmod(k, 3)
        x0, y0 = c * cw + (cw - side) // 2, r * ch + (ch - side) // 2
        frame[y0 : y0 + side, x0 : x0 + side] = tile
    return frame


def run_case(perception: ImagePerception, n_persons: int, n_frames: int) -> dict[str, float]:
    """Mean stage times (ms), fps, persons found and wire bytes per person for one scene."""
    jpeg = cv2.imencode(".jpg", scene(n_persons), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
    perception.reset()
    rows, found, wire = [], [], []
    for i in range(n_frames + 2):
        c0 = time.process_time()
        t0 = time.perf_counter()
        img = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        decode_ms = (time.perf_counter() - t0) * 1e3
        frame = SourceFrame(frame_index=i, capture_time_s=i / RATE_HZ, payload=img)
        percepts = perception.perceive(frame, None)
        total = (time.perf_counter() - t0) * 1e3
        cpu = (time.process_time() - c0) * 1e3
        tm = perception.times
        if i >= 2:  # warm-up
            rows.append((decode_ms, tm.detect if tm.detected else np.nan, tm.crop, tm.pose, tm.post, total,
                         tm.pose / max(tm.n_crops, 1), cpu,
                         tm.detect_cpu if tm.detected else np.nan, tm.pose_cpu / max(tm.n_crops, 1)))
            found.append(len(percepts))
            msg = Percepts(frame_index=i, capture_time_s=i / RATE_HZ, persons=percepts)
            b = encode(msg, Encoding.msgpack)
            wire.append(len(b) / max(len(percepts), 1))
    a = np.array(rows)
    m = np.mean(a, axis=0)
    detected = ~np.isnan(a[:, 1])  # no detector frame after warm-up with fewer than 29 frames
    m[1] = a[detected, 1].mean() if detected.any() else np.nan
    m[8] = a[detected, 8].mean() if detected.any() else np.nan
    track_total = np.mean(a[np.isnan(a[:, 1]), 5]) if np.isnan(a[:, 1]).any() else m[5]
    return {"decode": m[0], "detect": m[1], "crop": m[2], "pose": m[3], "post": m[4], "total": m[5],
            "fps": 1e3 / m[5], "fps_tracking": 1e3 / track_total, "pose_per_crop": m[6],
            "persons": float(np.mean(found)), "bytes_per_person": float(np.mean(wire)),
            "cpu": m[7], "fps_cpu": 1e3 / m[7], "detect_cpu": m[8], "pose_cpu_per_crop": m[9]}


def main(args: argparse.Namespace) -> int:
    perception = ImagePerception(ImagePipelineSettings(threads=args.threads))
    res = {n: run_case(perception, n, args.frames) for n in (1, 3, 6)}
    if not args.json:
        print(f"edge perception, {FRAME_W}×{FRAME_H} JPEG frames, {args.threads} thread(s), "
              f"detector 1/s at {RATE_HZ:.0f} Hz capture; ms per frame (detect: mean of detector frames)")
        print(f"{'persons':>7} {'found':>5} {'decode':>7} {'detect':>7} {'crop':>6} {'pose':>6} {'post':>6} "
              f"{'total':>6} {'fps':>6} {'pose/crop':>9} {'B/person':>8} {'CPU ms':>7} {'fps CPU':>7}")
        for n, r in res.items():
            print(f"{n:>7} {r['persons']:>5.1f} {r['decode']:>7.2f} {r['detect']:>7.2f} {r['crop']:>6.2f} "
                  f"{r['pose']:>6.2f} {r['post']:>6.2f} {r['total']:>6.2f} {r['fps']:>6.1f} "
                  f"{r['pose_per_crop']:>9.2f} {r['bytes_per_person']:>8.0f} {r['cpu']:>7.2f} {r['fps_cpu']:>7.1f}")
    summary = {
        "pose_ms_per_crop": round(float(np.mean([r["pose_per_crop"] for r in res.values()])), 2),
        "detector_ms": round(float(np.mean([r["detect"] for r in res.values()])), 2),
        "fps": {str(n): round(r["fps"], 1) for n, r in res.items()},
        "bytes_per_person_frame": round(float(np.mean([r["bytes_per_person"] for r in res.values()])), 1),
        "persons_found": {str(n): round(r["persons"], 2) for n, r in res.items()},
        # Frames/s from the process's CPU time per frame: what one free core would sustain, less
        # sensitive than wall time to other work on a shared machine.
        "fps_cpu": {str(n): round(r["fps_cpu"], 1) for n, r in res.items()},
        "pose_cpu_ms_per_crop": round(float(np.mean([r["pose_cpu_per_crop"] for r in res.values()])), 2),
        "detector_cpu_ms": round(float(np.mean([r["detect_cpu"] for r in res.values()])), 2),
        "threads": args.threads,
    }
    print(json.dumps(summary))
    return 0
