"""End to end: a short Shelf window through the real backend and five real sensor processes over
WebSockets, feedback loop live; a PCP floor so a regression anywhere in the loop fails CI.
Skipped when ../shared/data/shelf is absent."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from smartedge.bench.pcp import load_ground_truth, pcp
from smartedge.bench.shelf import GT_FILE, run_live, scene_predictions

SHELF = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "shelf"
FIRST, LAST = 300, 375

pytestmark = pytest.mark.skipif(not (SHELF / GT_FILE).exists(), reason="Shelf data absent")


def test_live_shelf_window_with_feedback_keeps_its_pcp(tmp_path: Path) -> None:
    scene_log, fb_logs = run_live(SHELF, tmp_path, feedback=True, first_frame=FIRST, last_frame=LAST)
    predictions = scene_predictions(scene_log)
    gt = {f: g for f, g in load_ground_truth(SHELF / GT_FILE).items() if FIRST <= f <= LAST}
    score = pcp(predictions, gt)
    # Measured on the loaded 2-core machine (load 3-5, other engineers' jobs running), 7 runs: avg
    # 92.4-98.6, typically 97.4-98.6 (frames 300-312 hold the known misses of actor3's right arm;
    # a frame lost or fused from 1-2 views while a sensor process stalls costs 1.3 each). Offline
    # the same window scores 98.6. The regressions this guards against score far lower: frameset
    # sync dropping late views 74-85, sensors starting after the replay 83, feedback drift.
    assert score["avg"] is not None and score["avg"] >= 90.0, score
    assert len(predictions) >= 0.95 * (LAST - FIRST + 1)
    # The loop is closed: every sensor received feedback for most of its frames.
    for path in fb_logs:
        lines = path.read_text().splitlines()
        assert len(lines) >= 0.8 * (LAST - FIRST + 1), path
        assert all(json.loads(line)["persons"] >= 0 for line in lines)
