import time
from pathlib import Path

import numpy as np
import pytest

from edge_client.perception.bottomup import BODY25_LIMBS, BottomUpPerception
from edge_client.sources.shelf import (
    ShelfFormatError,
    ShelfSource,
    from_spec,
    load_calibration,
    parse_detections,
    shelf_projection,
)

SHELF = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "shelf"
needs_shelf = pytest.mark.skipif(not (SHELF / "calibration.json").is_file(), reason="Shelf data absent")


def test_parse_tiny_file(tmp_path):
    # One frame: joint 0 has two candidates, joint 1 one, the rest none; limb (1, 0) is 1×2.
    blocks = ["2", "0.5 1.0", "0.0 1.0", "0.9 0.8", "1", "0.25", "0.5", "0.7"] + ["0"] * 23
    limbs = ["0.6 0.3" if (a, b) == (1, 0) else "" for a, b in BODY25_LIMBS]
    (tmp_path / "0.txt").write_text("4 1\n" + "\n".join(blocks + [x for x in limbs if x]) + "\n")
    [f] = parse_detections(tmp_path / "0.txt")
    np.testing.assert_allclose(f.uv_px[0], [[515.5, 0.0], [1031.0, 775.0]])
    np.testing.assert_allclose(f.conf[1], [0.7])
    np.testing.assert_allclose(f.paf[BODY25_LIMBS.index((1, 0))], [[0.6, 0.3]])
    assert f.paf[0].shape == (1, 0)
    (tmp_path / "1.txt").write_text("4 2\n" + "\n".join(blocks) + "\n")
    with pytest.raises(ShelfFormatError):
        parse_detections(tmp_path / "1.txt")


def test_from_spec_rejects_bad_specs():
    with pytest.raises(ValueError):
        from_spec("shelf:onlydir")
    with pytest.raises(ValueError):
        from_spec("sim:x:0")


@needs_shelf
def test_calibration_and_detections_shapes():
    calib = load_calibration(SHELF / "calibration.json")
    assert sorted(calib) == ["0", "1", "2", "3", "4"]
    intr, extr = calib["0"]
    assert (intr.width_px, intr.height_px) == (1032, 776) and intr.distortion == []
    # Cameras look at the shelf scene from around 2–5 m, above the floor.
    for _, e in calib.values():
        c = e.matrix()[:3, 3]
        assert 1.0 < np.linalg.norm(c[:2]) < 8.0 and c[2] > 0.5
    frames = parse_detections(SHELF / "detection" / "0.txt")
    assert len(frames) == 301
    f = frames[0]
    assert len(f.uv_px) == 25 and len(f.paf) == 26
    for (a, b), paf in zip(f.limbs, f.paf, strict=True):
        assert paf.shape == (len(f.conf[a]), len(f.conf[b]))
    allp = np.concatenate([u for fr in frames for u in fr.uv_px])
    assert allp.min() >= 0 and allp[:, 0].max() <= 1031 and allp[:, 1].max() <= 775


@needs_shelf
def test_source_capture_times_and_projection():
    src = from_spec(f"shelf:{SHELF}:2", start_frame=300, end_frame=305, realtime=False, t0=100.0)
    frames = list(src.frames())
    assert [f.source_frame for f in frames] == list(range(300, 306))
    np.testing.assert_allclose([f.capture_time_s for f in frames], 100.0 + np.arange(6) / 25.0)
    # A point 3 m in front of the camera projects to the principal point.
    P = shelf_projection(src.intrinsics, src.extrinsics_guess)
    T = src.extrinsics_guess.matrix()
    x = P @ np.append(T[:3, 3] + 3.0 * T[:3, 2], 1.0)
    np.testing.assert_allclose(x[:2] / x[2], src.intrinsics.K_matrix()[:2, 2], atol=1e-6)
    persons = BottomUpPerception().perceive(frames[0], None)
    assert 2 <= len(persons) <= 6


@needs_shelf
def test_realtime_pacing():
    src = ShelfSource(SHELF, 0, start_frame=300, end_frame=303, fps=25.0, realtime=True)
    t = time.perf_counter()
    n = sum(1 for _ in src.frames())
    assert n == 4 and time.perf_counter() - t >= 3 / 25.0 - 0.01
