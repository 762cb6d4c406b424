"""A short real Shelf window through the fusion pipeline (skipped when the data is absent).

Detections are assembled by the edge's bottom-up perception without feedback, exactly what a
replaying sensor sends; PCP under the data README's protocol on the development frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api.camera import CameraModel
from api.messages import Percepts
from server.fusion.pipeline import FusionPipeline, FusionSettings
from server.fusion.types import Frameset, View

SHELF = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "shelf"
FIRST, LAST = 300, 360

pytestmark = pytest.mark.skipif(not (SHELF / "calibration.json").exists(), reason="Shelf data absent")


def test_shelf_window_pcp_floor_and_speed() -> None:
    from edge_client.perception.bottomup import BottomUpPerception
    from edge_client.sources.shelf import ShelfSource, load_calibration
    from smartedge.bench.pcp import load_ground_truth, pcp

    calib = load_calibration(SHELF / "calibration.json")
    cams = {c: CameraModel(i, e.matrix()) for c, (i, e) in calib.items()}
    per_cam = {}
    for c in cams:
        perception = BottomUpPerception()
        per_cam[c] = [Percepts(frame_index=f.frame_index, capture_time_s=f.capture_time_s,
                               persons=perception.perceive(f, None), source_frame=f.source_frame)
                      for f in ShelfSource(SHELF, c, FIRST, LAST, realtime=False, t0=0.0).frames()]
    gt = {f: g for f, g in load_ground_truth(SHELF / "gt_dev_frames_300_450.txt").items() if f <= LAST}
    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=1))
    preds, ms = {}, []
    for k in range(LAST - FIRST + 1):
        views = {c: View(c, per_cam[c][k], per_cam[c][k].capture_time_s) for c in cams}
        out = pipe.process(Frameset(k, per_cam["0"][k].capture_time_s, views), cams, {}, 0.0)
        ms.append(out.fusion_ms)
        preds[FIRST + k] = [(p.track_id, np.array([j if j is not None else [np.nan] * 3
                                                   for j in p.joints_xyz_m[:17]])) for p in out.scene.persons]
    score = pcp(preds, gt)
    # Measured: actor1 100.0, actor3 96.6 on 300–360 (avg 98.3); the floor leaves 1.3 points.
    assert score["avg"] is not None and score["avg"] >= 97.0, score
    assert np.median(ms) < 50.0  # a generous CI bound; the benchmark measures the real figure
