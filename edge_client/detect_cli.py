"""`smartedge detect IMAGE… [--json] [--draw OUT.png]`: the sensor's detector and pose model on stills.

Per image: the persons found with box, score and the 17 COCO keypoints (u, v, conf), image pixels.
`--json` prints one JSON object per image and line; `--draw` writes an overlay (one image: that
file; several: OUT with the image's name appended before the suffix). Greyscale images work.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from api.joints import COCO17, COCO_EDGES
from edge_client.perception.image_pipeline import ImagePerception, ImagePipelineSettings, Persons


def add_detect_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="image files (any OpenCV format)")
    parser.add_argument("--json", action="store_true", help="one JSON object per image")
    parser.add_argument("--draw", default=None, metavar="OUT.png", help="write an overlay picture")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")


def persons_json(image: str, persons: Persons) -> dict[str, object]:
    """{"image", "persons": [{"box", "score", "keypoints": [[u, v, conf] ×17]}]} (image pixels)."""
    return {"image": image, "persons": [
        {"box": [round(float(x), 1) for x in persons.box_px[i]],
         "score": round(float(persons.score[i]), 3),
         "keypoints": [[round(float(u), 1), round(float(v), 1), round(float(c), 3)]
                       for (u, v), c in zip(persons.uv_px[i], persons.conf[i], strict=True)]}
        for i in range(persons.n)]}


def draw_overlay(image: NDArray[np.uint8], persons: Persons) -> NDArray[np.uint8]:
    """BGR copy of `image` with boxes, skeletons and 2σ covariance ellipses of confident joints."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image[..., :3].copy()
    lw = max(1, round(max(out.shape[:2]) / 400))
    for i in range(persons.n):
        x0, y0, x1, y1 = persons.box_px[i].round().astype(int)
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 200, 255), lw)
        uv, conf = persons.uv_px[i], persons.conf[i]
        for a, b in COCO_EDGES:
            if conf[a] > 0 and conf[b] > 0:
                cv2.line(out, tuple(uv[a].round().astype(int)), tuple(uv[b].round().astype(int)),
                         (255, 200, 0), lw, cv2.LINE_AA)
        for j in np.flatnonzero(conf > 0):
            w, V = np.linalg.eigh(persons.cov_px2[i, j])
            axes = tuple(int(round(2 * np.sqrt(max(x, 0.0)))) for x in w)
            ang = float(np.degrees(np.arctan2(V[1, 0], V[0, 0])))
            centre = tuple(uv[j].round().astype(int))
            cv2.ellipse(out, centre, axes, ang, 0, 360, (0, 0, 255), max(1, lw // 2), cv2.LINE_AA)
            colour = (0, 255, 0) if COCO17[j].startswith("l_") else (255, 0, 255)
            cv2.circle(out, centre, lw + 1, colour, -1, cv2.LINE_AA)
    return out


def _draw_path(draw: str, image: str, many: bool) -> Path:
    p = Path(draw)
    return p.with_name(f"{p.stem}_{Path(image).stem}{p.suffix or '.png'}") if many else p


def run_detect(args: argparse.Namespace) -> int:
    """Run on every image; 0 when all images were read, 2 when one could not be."""
    perception = ImagePerception(ImagePipelineSettings(threads=args.threads))
    status = 0
    for path in args.images:
        if not os.path.isfile(path):  # say so ourselves rather than through OpenCV's warning
            print(f"{path}: no such file", file=sys.stderr)
            status = 2
            continue
        image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if image is None:
            print(f"{path}: cannot read image (not an image format OpenCV decodes)", file=sys.stderr)
            status = 2
            continue
        if image.dtype != np.uint8:  # 16-bit PNGs
            image = (image / 257).astype(np.uint8)
        perception.reset()
        persons = perception.process(image, 0.0, force_detect=True)
        if args.json:
            print(json.dumps(persons_json(path, persons)))
        else:
            print(f"{path}: {persons.n} person(s)")
            for i in range(persons.n):
                x0, y0, x1, y1 = persons.box_px[i]
                print(f"  person {i}: box ({x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f})"
                      f" score {persons.score[i]:.2f}")
                for j, name in enumerate(COCO17):
                    u, v = persons.uv_px[i, j]
                    print(f"    {name:<11} u {u:7.1f}  v {v:7.1f}  conf {persons.conf[i, j]:.2f}")
        if args.draw:
            cv2.imwrite(str(_draw_path(args.draw, path, len(args.images) > 1)), draw_overlay(image, persons))
    return status
