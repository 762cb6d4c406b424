from pathlib import Path

import numpy as np
import pytest

from api.joints import J
from smartedge.bench.pcp import (
    coco17_to_shelf14,
    joint_error_mm,
    load_ground_truth,
    pcp,
    pose_line,
    prediction_15,
    read_poses_jsonl,
)

SHELF = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "shelf"


def coco_person(offset=(0.0, 0.0, 0.0)):
    """A standing person in COCO-17 (metres), symmetric about x = 0, facing −y."""
    x = np.array([
        (0, -0.1, 1.65), (-0.03, -0.08, 1.70), (0.03, -0.08, 1.70), (-0.08, 0, 1.68), (0.08, 0, 1.68),
        (-0.2, 0, 1.45), (0.2, 0, 1.45), (-0.25, 0, 1.15), (0.25, 0, 1.15), (-0.27, 0, 0.9), (0.27, 0, 0.9),
        (-0.1, 0, 0.95), (0.1, 0, 0.95), (-0.1, 0, 0.5), (0.1, 0, 0.5), (-0.1, 0, 0.08), (0.1, 0, 0.08),
    ])
    return x + np.asarray(offset)


def gt_of(coco):
    return prediction_15(coco)


def test_head_construction_and_partner_rule():
    x = coco_person()
    s = coco17_to_shelf14(x)
    np.testing.assert_allclose(s[0], x[J["r_ankle"]])
    np.testing.assert_allclose(s[9], x[J["l_shoulder"]])
    mid_sho, hc = np.array([0, 0, 1.45]), np.array([0, 0, 1.68])
    hb = 0.5 * (mid_sho + hc)
    ht = hb + 2 * (hc - hb)
    t = mid_sho + (x[0] - mid_sho) * [0.75, 0.75, 1.5]
    b = mid_sho + 0.5 * (x[0] - mid_sho)
    np.testing.assert_allclose(s[13], 0.75 * t + 0.25 * ht)
    np.testing.assert_allclose(s[12], 0.75 * b + 0.25 * hb)
    y = x.copy()
    y[J["l_ear"]] = np.nan
    y[J["r_hip"]] = np.nan
    sy = coco17_to_shelf14(y)
    np.testing.assert_allclose(sy[2], x[J["l_hip"]])  # R-hip takes L-hip
    assert np.all(np.isfinite(sy))


def test_perfect_prediction_scores_100_and_missing_person_0():
    gt = {300: {0: gt_of(coco_person()), 1: gt_of(coco_person((2, 0, 0)))},
          301: {0: gt_of(coco_person((0.1, 0, 0)))}}
    preds = {300: [(5, coco_person((2, 0, 0))), (4, coco_person())], 301: [(4, coco_person((0.1, 0, 0)))]}
    r = pcp(preds, gt)
    assert r == {"actor1": 100.0, "actor2": 100.0, "actor3": None, "avg": 100.0}
    r = pcp({300: preds[300]}, gt)  # frame 301 has no prediction: actor 1 loses 10 of 20 parts
    assert r["actor1"] == 50.0 and r["actor2"] == 100.0 and r["avg"] == 75.0


def test_shifted_limb_and_closest_person_selection():
    gt = {300: {0: gt_of(coco_person())}}
    bad = coco_person()
    bad[J["l_wrist"]] += [0.0, 0.0, -0.4]  # lower left arm (0.25 m) off by 0.2 m mean > 0.125
    r = pcp({300: [(1, bad)]}, gt)
    assert r["actor1"] == pytest.approx(90.0)
    far = coco_person((3, 0, 0))
    assert pcp({300: [(2, far), (1, bad)]}, gt)["actor1"] == pytest.approx(90.0)
    assert pcp({300: [(2, far)]}, gt)["actor1"] == 0.0
    nan_person = np.full((17, 3), np.nan)
    assert pcp({300: [(3, nan_person)]}, gt)["actor1"] == 0.0


def test_joint_error_of_the_matched_person_and_missing_joints():
    gt = {300: {0: gt_of(coco_person()), 2: gt_of(coco_person((2, 0, 0)))}, 301: {0: gt_of(coco_person())}}
    bad = coco_person()
    bad[J["l_wrist"]] += [0.0, 0.0, -0.4]  # one of the 14 Shelf joints 0.4 m off
    far = coco_person((2, 0, 0))
    far[J["nose"]] = np.nan  # both head joints of actor 3's match unknown
    r = joint_error_mm({300: [(1, far), (2, bad)]}, gt)  # frame 301: no person at all
    assert r["actor1"] == pytest.approx(400.0 / 14) and r["actor2"] is None
    assert r["actor3"] == pytest.approx(0.0, abs=1e-9)
    assert r["all"] == pytest.approx(400.0 / 26) and r["missing"] == 14 + 2
    # A worse match elsewhere does not change which person is scored.
    assert joint_error_mm({300: [(2, bad), (3, coco_person((0.5, 0, 0)))]}, gt)["actor1"] == pytest.approx(400.0 / 14)


def test_jsonl_round_trip(tmp_path):
    x = coco_person()
    x[3] = np.nan
    p = tmp_path / "poses.jsonl"
    p.write_text(pose_line(300, [(7, x)]) + "\n" + pose_line(301, []) + "\n")
    back = read_poses_jsonl(p)
    assert sorted(back) == [300, 301] and back[301] == []
    pid, j = back[300][0]
    assert pid == 7 and np.isnan(j[3]).all()
    np.testing.assert_allclose(j[np.arange(17) != 3], x[np.arange(17) != 3], atol=1e-5)


@pytest.mark.skipif(not (SHELF / "gt_dev_frames_300_450.txt").is_file(), reason="Shelf data absent")
def test_ground_truth_loads_and_scores_itself():
    gt = load_ground_truth(SHELF / "gt_dev_frames_300_450.txt")
    assert sorted(gt)[0] == 300 and sorted(gt)[-1] == 450
    g = gt[300][0]
    assert g.shape == (15, 3)
    np.testing.assert_allclose(g[14], 0.5 * (g[2] + g[3]), atol=0.05)
