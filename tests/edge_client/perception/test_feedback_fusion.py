import numpy as np
import pytest

from api.covariance import from_wire
from api.joints import N_COCO
from api.messages import Feedback, FeedbackPerson
from edge_client.perception.feedback_fusion import (
    FeedbackSettings,
    box_iou,
    feedback_density_at,
    fresh_feedback,
    fuse_heatmaps,
    fuse_person_heatmaps,
    match_feedback,
    regularised_cov,
    regularised_precision_wire,
    render_feedback_heatmaps,
)


def fb_person(uv, box=(0.0, 0.0, 100.0, 200.0), conf=0.9, occluded=None, cov=(4.0, 0.0, 4.0), tid=1):
    uv = np.broadcast_to(np.asarray(uv, dtype=float), (N_COCO, 2))
    return FeedbackPerson(
        track_id=tid, box_px=list(box), uv_px=uv.tolist(), cov_px2=[list(cov)] * N_COCO,
        confidence=[conf] * N_COCO, occluded=occluded or [False] * N_COCO,
    )


def feedback(persons, t=10.0):
    return Feedback(frameset_id=1, capture_time_s=t, source_capture_time_s=t - 0.1, server_time_s=t,
                    persons=persons)


def test_positive_feedback_always_raises_and_zero_feedback_is_identity():
    rng = np.random.default_rng(0)
    H_det = rng.uniform(0, 1, (17, 8, 6))
    H_fb = rng.uniform(0.01, 1, (17, 8, 6))
    for a, b in [(0.15, 0.75), (0.056, 0.876), (0.3, 0.1)]:
        assert np.all(fuse_heatmaps(H_det, H_fb, a, b) > H_det)
        np.testing.assert_allclose(fuse_heatmaps(H_det, np.zeros_like(H_det), a, b), H_det, atol=1e-12)


def test_zero_gains_identity_and_normalisation():
    H_det = np.linspace(0, 1, 11)
    np.testing.assert_allclose(fuse_heatmaps(H_det, 1.0, 0.0, 0.0), H_det)
    # s = 1/(1−α−β): both maps at 1 give s·1 exactly.
    assert fuse_heatmaps(1.0, 1.0, 0.15, 0.75) == pytest.approx(10.0)
    assert fuse_heatmaps(0.0, 1.0, 0.15, 0.75) == pytest.approx(1.5)
    with pytest.raises(ValueError):
        fuse_heatmaps(H_det, H_det, 0.5, 0.5)
    with pytest.raises(ValueError):
        FeedbackSettings(alpha=0.2, beta=0.8)


def test_rendered_heatmap_peak_floor_cap_and_3sigma_support():
    H = render_feedback_heatmaps([[10.0, 12.0], [30.0, 30.0]], [[0.0, 0.0, 0.0], [1e6, 0.0, 1e6]], (40, 50))
    assert H.shape == (2, 40, 50)
    assert H[0, 12, 10] == pytest.approx(1.0)
    # Floor 1.5 px² → σ² = 1.5 on a zero covariance: one pixel off gives exp(−1/3).
    assert H[0, 12, 11] == pytest.approx(np.exp(-0.5 / 1.5))
    # Cap σ = 10: 30 px away is exactly 3σ (kept), 31 px is beyond (zero).
    assert H[1, 30, 0] == pytest.approx(np.exp(-0.5 * 9.0)) and H[1, 0, 0] == 0.0
    S = regularised_cov([1e6, 0.0, 1e6], 1.5, 10.0)
    np.testing.assert_allclose(S, 100.0 * np.eye(2))


def test_closed_form_regularisation_matches_the_eigendecomposition():
    # Random, anisotropic, isotropic (equal eigenvalues), diagonal and zero covariances, px².
    rng = np.random.default_rng(7)
    L = rng.normal(size=(500, 2, 2)) * np.exp(rng.uniform(-3, 4, (500, 1, 1)))
    S = L @ np.swapaxes(L, -1, -2)
    cov = np.stack([S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]], axis=-1)
    cov[:50] = [5.0, 0.0, 5.0]
    cov[50:100, 1] = 0.0
    cov[100:110] = 0.0
    for floor_px2, cap_px in ((0.0, 1e4), (1.5, 10.0), (4.0, 2.0)):
        w, V = np.linalg.eigh(from_wire(cov, floor_px2))
        ref = (V * np.clip(w, 1e-6, cap_px**2)[..., None, :]) @ np.swapaxes(V, -1, -2)
        np.testing.assert_allclose(regularised_cov(cov, floor_px2, cap_px), ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(from_wire(regularised_precision_wire(cov, floor_px2, cap_px)),
                                   np.linalg.inv(ref), rtol=1e-7, atol=1e-9)
    # A covariance wider than the cap along one axis only is capped along that axis.
    np.testing.assert_allclose(regularised_cov([400.0, 0.0, 1.0], 0.0, 10.0), np.diag([100.0, 1.0]))


def test_density_matches_render_and_is_vectorised():
    cov = np.array([[9.0, 3.0, 4.0]])
    H = render_feedback_heatmaps([[20.0, 15.0]], cov, (30, 40))
    ys, xs = np.mgrid[0:30, 0:40]
    q = np.stack([xs, ys], axis=-1).astype(float)
    d = feedback_density_at(q, np.array([20.0, 15.0]), cov[0])
    np.testing.assert_allclose(d, H[0], atol=1e-12)
    assert feedback_density_at(np.array([np.nan, 1.0]), np.zeros(2), np.ones(3)) == 0.0


def test_occluded_joint_takes_feedback():
    H_det = np.zeros((2, 10, 10))
    H_det[1, 5, 5] = 0.8
    H_fb = render_feedback_heatmaps([[3.0, 3.0], [7.0, 7.0]], np.zeros((2, 3)), (10, 10))
    s = FeedbackSettings()
    H = fuse_person_heatmaps(H_det, H_fb, np.array([0.7, 0.7]), np.array([True, False]), s)
    np.testing.assert_allclose(H[0], 0.7 * H_fb[0])
    assert H[1].max() > H_det[1].max()


def test_match_feedback_hungarian_and_min_iou():
    det = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [100, 100, 110, 110]], dtype=float)
    fb = np.array([[21, 0, 31, 10], [1, 0, 11, 10], [200, 200, 210, 210]], dtype=float)
    pairs = match_feedback(det, fb, 0.4)
    assert pairs.tolist() == [[0, 1], [1, 0]]
    assert box_iou(det, fb)[2].max() == 0.0
    # Assignment, not greedy: a greedy pick of the best IoU would leave detection 1 unmatched.
    det2 = np.array([[0, 0, 10, 10], [4, 0, 14, 10]], dtype=float)
    fb2 = np.array([[2, 0, 12, 10], [-2, 0, 8, 10]], dtype=float)
    assert {tuple(p) for p in match_feedback(det2, fb2, 0.4).tolist()} == {(0, 1), (1, 0)}
    assert match_feedback(np.zeros((0, 4)), fb, 0.4).shape == (0, 2)


def test_stale_feedback_is_ignored():
    f = feedback([fb_person([5.0, 5.0])], t=10.0)
    s = FeedbackSettings(max_age_s=1.0)
    assert len(fresh_feedback(f, 10.9, s)) == 1
    assert fresh_feedback(f, 11.2, s) == []
    assert fresh_feedback(f, 8.5, s) == []
    assert fresh_feedback(f, 10.0, FeedbackSettings(enabled=False)) == []
    assert fresh_feedback(None, 10.0, s) == []
    # By default a prediction more than 0.5 s from the frame is no longer used (measured on Shelf).
    assert len(fresh_feedback(f, 10.45, FeedbackSettings())) == 1
    assert fresh_feedback(f, 10.6, FeedbackSettings()) == []


def test_agrees_with_feedback_is_the_chi2_gate_on_the_summed_covariance():
    from edge_client.perception.feedback_fusion import CHI2_2D_99, agrees_with_feedback

    cov_det, cov_fb = np.array([3.0, 0.0, 3.0]), np.array([1.0, 0.0, 1.0])  # sum σ² = 4 px² per axis
    r = 2.0 * np.sqrt(CHI2_2D_99)  # the gate's radius, px
    uv = np.array([[r - 0.01, 0.0], [r + 0.01, 0.0], [0.0, 0.0], [np.nan, 0.0]])
    np.testing.assert_array_equal(agrees_with_feedback(uv, cov_det, np.zeros(2), cov_fb),
                                  [True, False, True, False])
    # An elongated covariance gates along its axes: 6 px along x passes where σx = 4, not along y (σy = 1).
    long_x = np.array([15.0, 0.0, 0.0])
    np.testing.assert_array_equal(agrees_with_feedback([[6.0, 0.0], [0.0, 6.0]], long_x, np.zeros(2), cov_fb),
                                  [True, False])
