"""Per-joint depth on synthetic depth images: median, robust σ, validity range, edges, wiring."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge_client.perception.depth import QUANTUM_M, joint_depths


def test_flat_depth_gives_its_value_and_the_quantisation_floor() -> None:
    D = np.full((48, 64), 2500, np.uint16)
    z, s = joint_depths(D, np.array([[[10.2, 20.7], [40.0, 5.0]]]), np.array([[0.9, 0.5]]))
    assert z.shape == (1, 2)
    np.testing.assert_allclose(z, 2.5)
    np.testing.assert_allclose(s, QUANTUM_M / np.sqrt(12.0))


def test_median_ignores_background_on_a_limb_edge_and_sigma_follows_the_spread() -> None:
    rng = np.random.default_rng(3)
    D = (1800 + rng.normal(0, 20, (60, 80))).astype(np.uint16)  # a body at 1.8 m, σ 2 cm
    D[:, 42:] = 4000  # wall behind, right of x = 41.5
    uv = np.array([[[40.0, 30.0]]])  # window x 38–42: 4 of 5 columns on the body
    z, s = joint_depths(D, uv, np.ones((1, 1)))
    assert z[0, 0] == pytest.approx(1.8, abs=0.02)
    # Pure body pixels: σ ≈ the 2 cm noise.
    z2, s2 = joint_depths(D, np.array([[[20.0, 30.0]]]), np.ones((1, 1)))
    assert s2[0, 0] == pytest.approx(0.02, rel=0.4)
    assert s[0, 0] > s2[0, 0] * 0.8


def test_invalid_range_holes_unconfident_and_outside_joints_have_no_depth() -> None:
    D = np.full((40, 40), 1500, np.uint16)
    D[0:10, 0:10] = 0  # holes
    D[30:, 30:] = 12000  # beyond 10 m
    D[10:20, 30:] = 200  # nearer than 0.3 m
    uv = np.array([[[5.0, 5.0], [35.0, 35.0], [35.0, 15.0], [20.0, 20.0], [20.0, 20.0], [-30.0, 5.0]]])
    conf = np.array([[1.0, 1.0, 1.0, 0.0, 1.0, 1.0]])
    z, s = joint_depths(D, uv, conf)
    np.testing.assert_array_equal(z[0, [0, 1, 2, 3, 5]], 0.0)
    np.testing.assert_array_equal(s[0, [0, 1, 2, 3, 5]], 0.0)
    assert z[0, 4] == pytest.approx(1.5)


def test_window_partly_outside_the_image_uses_the_inside_pixels() -> None:
    D = np.full((20, 20), 3000, np.uint16)
    z, _ = joint_depths(D, np.array([[[0.0, 19.0]]]), np.ones((1, 1)))  # 3×3 of the 5×5 inside
    assert z[0, 0] == pytest.approx(3.0)


def test_image_perception_sends_depth_of_an_rgbd_frame() -> None:
    from pathlib import Path

    from edge_client.perception.image_pipeline import ImagePerception
    from edge_client.sources.base import SourceFrame

    img = cv2.imread(str(Path(__file__).resolve().parents[2] / "data" / "astronaut.jpg"))
    depth = np.full(img.shape[:2], 2200, np.uint16)
    frame = SourceFrame(frame_index=0, capture_time_s=0.0, payload=img, extra={"depth_mm": depth})
    (p,) = ImagePerception().perceive(frame, None)
    conf, z = np.array(p.confidence), np.array(p.depth_m)
    assert (conf > 0).sum() >= 5
    np.testing.assert_allclose(z[conf > 0], 2.2, atol=2e-3)  # float16 on the wire
    assert np.all(z[conf == 0] == 0) and p.depth_sigma_m is not None
