"""Heatmap peaks, covariances and the heatmap ↔ crop ↔ image maps."""

from __future__ import annotations

import numpy as np
import pytest

from edge_client.perception.heatmap_keypoints import (
    apply_affine,
    crop_to_heatmap,
    heatmap_affines,
    heatmap_covariance,
    heatmap_to_crop,
    invert_affine,
    subpixel_peaks,
    transform_covariance,
    truncation_factor,
)
from edge_client.perception.pose_model import roi_affines


def gaussian_map(mu: np.ndarray, S: np.ndarray, shape: tuple[int, int] = (64, 64),
                 peak: float = 1.0) -> np.ndarray:
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    d = np.stack([xs - mu[0], ys - mu[1]], -1)
    m2 = np.einsum("...i,ij,...j->...", d, np.linalg.inv(S), d)
    return peak * np.exp(-0.5 * m2)


def rotated_cov(s_major: float, s_minor: float, theta: float) -> np.ndarray:
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return R @ np.diag([s_major**2, s_minor**2]) @ R.T


@pytest.mark.parametrize("theta", [0.0, 0.6, -1.1])
def test_rotated_anisotropic_gaussian_gives_back_its_covariance(theta: float) -> None:
    S = rotated_cov(3.0, 1.5, theta)
    mu = np.array([30.3, 27.8])
    H = gaussian_map(mu, S)[None, None]
    uv, conf = subpixel_peaks(H)
    cov = heatmap_covariance(H, uv)[0, 0]
    assert conf[0, 0] == pytest.approx(1.0, abs=0.05)
    assert np.linalg.norm(uv[0, 0] - mu) < 0.15
    np.testing.assert_allclose(cov, S, atol=0.06 * np.abs(S).max())
    # Orientation of the major axis survives (mod π).
    w, V = np.linalg.eigh(cov)
    ang = np.arctan2(V[1, 1], V[0, 1])
    assert abs(np.sin(ang - theta)) < 0.05


def test_covariance_without_truncation_correction_would_be_too_small() -> None:
    # The correction matters: the raw truncated moment of a Gaussian at 0.05 is 0.84 Σ.
    assert truncation_factor(np.array(1.0), 0.05) == pytest.approx(0.842, abs=0.002)
    assert truncation_factor(np.array(1.0), 1e-9) == pytest.approx(1.0, abs=1e-3)


def test_lower_peak_same_shape_same_covariance() -> None:
    S = rotated_cov(2.5, 1.2, 0.3)
    H = np.stack([gaussian_map(np.array([20.0, 40.0]), S, peak=p) for p in (1.0, 0.4)])[:, None]
    uv, conf = subpixel_peaks(H)
    cov = heatmap_covariance(H, uv)
    np.testing.assert_allclose(conf[:, 0], [1.0, 0.4], atol=0.02)
    np.testing.assert_allclose(cov[0, 0], cov[1, 0], atol=0.08 * np.abs(S).max())


def test_flat_map_gets_wide_covariance_and_sharp_peak_gets_floor() -> None:
    flat = np.full((1, 1, 64, 64), 0.01)
    sharp = np.zeros((1, 1, 64, 64))
    sharp[0, 0, 10, 12] = 0.9
    for H, lo in ((flat, 50.0), (sharp, 1 / 12 - 1e-9)):
        uv, _ = subpixel_peaks(H)
        cov = heatmap_covariance(H, uv)[0, 0]
        assert np.all(np.linalg.eigvalsh(cov) >= lo)
    uv, _ = subpixel_peaks(sharp)
    np.testing.assert_allclose(uv[0, 0], [12, 10])


def test_heatmap_crop_image_round_trip_and_covariance_transform() -> None:
    rng = np.random.default_rng(0)
    A_img_crop = roi_affines(np.array([[300.0, 200.0], [50.0, 400.0]]), np.array([512.0, 130.0]),
                             np.array([0.4, -2.0]))
    uv_hm = rng.uniform(0, 64, (2, 17, 2))
    np.testing.assert_allclose(crop_to_heatmap(heatmap_to_crop(uv_hm, 4.0), 4.0), uv_hm)
    A_img_hm = heatmap_affines(A_img_crop, 4.0)
    via_crop = apply_affine(A_img_crop, heatmap_to_crop(uv_hm, 4.0))
    np.testing.assert_allclose(apply_affine(A_img_hm, uv_hm), via_crop, atol=1e-9)
    np.testing.assert_allclose(apply_affine(invert_affine(A_img_hm), via_crop), uv_hm, atol=1e-9)
    # Σ_img = L Σ_hm Lᵀ: a small displacement δ with covariance Σ maps as L δ (check empirically).
    S = rotated_cov(2.0, 0.7, 1.0)
    d = rng.multivariate_normal([0, 0], S, 200_000)
    L = A_img_hm[0, :, :2]
    emp = np.cov((d @ L.T).T)
    got = transform_covariance(A_img_hm[:1], S[None, None])[0, 0]
    np.testing.assert_allclose(got, emp, rtol=0.02, atol=0.02 * np.abs(emp).max())
    # Side 512 px over a 64-px heatmap: 8 image px per heatmap px, so σ scales by 8.
    np.testing.assert_allclose(np.linalg.eigvalsh(got), np.linalg.eigvalsh(S) * 64, rtol=1e-9)
