"""End to end: a short Shelf window through the real backend and five real sensor processes over
WebSockets, feedback loop live; a PCP floor so a regression anywhere in the loop fails CI.
Skipped when ../shared/data/shelf is absent."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from api.rest import SceneState
from smartedge.bench.pcp import load_ground_truth, pcp
from smartedge.bench.shelf import GT_FILE, run_live, scene_predictions

SHELF = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "shelf"
FIRST, LAST = 300, 375
N_FRAMES = LAST - FIRST + 1
# Views a frame needs to be scored: with 3 of the 5 cameras every actor is seen twice or more. A frame
# fused from 1-2 views (a sensor process stalled: its frames arrived late or were dropped as stale) is
# a matter of the machine's load, and counted separately.
MIN_VIEWS = 3

pytestmark = pytest.mark.skipif(not (SHELF / GT_FILE).exists(), reason="Shelf data absent")


def views_per_frame(scene_log: Path) -> dict[int, int]:
    """{Shelf frame: the most views any of its framesets was fused from} over the scene log."""
    views: dict[int, int] = {}
    for line in scene_log.read_text().splitlines():
        scene = SceneState.model_validate_json(line)
        if scene.source_frame is not None:
            n = len(scene.sensors_in_frameset)
            views[scene.source_frame] = max(n, views.get(scene.source_frame, 0))
    return views


def test_live_shelf_window_with_feedback_keeps_its_pcp(tmp_path: Path) -> None:
    scene_log, fb_logs = run_live(SHELF, tmp_path, feedback=True, first_frame=FIRST, last_frame=LAST)
    predictions = scene_predictions(scene_log)
    views = views_per_frame(scene_log)
    well_seen = {f for f, n in views.items() if n >= MIN_VIEWS}
    gt = {f: g for f, g in load_ground_truth(SHELF / GT_FILE).items() if f in well_seen and FIRST <= f <= LAST}
    # Most frames were fused from enough views. Generous: at load 15-17 (5 sensor processes and the
    # server on 2 cores) 61 of the 76 were, 71 fused at all, in short gaps of 1-4 frames where the
    # sensors stalled together (they recover: newest wins); PCP 92.2 over all, 98.4 over those 61.
    assert len(well_seen & set(range(FIRST, LAST + 1))) >= 0.6 * N_FRAMES, sorted(views.items())
    assert len(predictions) >= 0.6 * N_FRAMES
    # PCP of the frames fused from >= 3 views, so a frame lost to the machine's load does not count
    # as a miss of the loop. Offline the window scores 98.6; frames 300-312 hold the known misses of
    # actor3's right arm. The regressions this guards against score far lower: frameset sync dropping
    # late views 74-85, feedback drift, a broken triangulation or association.
    score = pcp(predictions, gt)
    assert score["avg"] is not None and score["avg"] >= 90.0, score
    # The loop is closed: every sensor received feedback for most of its frames (58-64 of 76 at load 15-17).
    for path in fb_logs:
        lines = path.read_text().splitlines()
        assert len(lines) >= 0.6 * N_FRAMES, path
        assert all(json.loads(line)["persons"] >= 0 for line in lines)
