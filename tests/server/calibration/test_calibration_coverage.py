from __future__ import annotations

import numpy as np
import pytest

from api.camera import CameraModel, Intrinsics
from server.calibration.coverage import (
    GRID_COLS,
    GRID_ROWS,
    LOW_COVERAGE,
    cell_counts,
    coverage_advice,
    covered_share,
    image_cells,
)

W, H = 800, 600
K = [[500.0, 0.0, 400.0], [0.0, 500.0, 300.0], [0.0, 0.0, 1.0]]


def camera(distortion: list[float] | None = None) -> CameraModel:
    return CameraModel(Intrinsics(K=K, distortion=distortion or [], width_px=W, height_px=H), np.eye(4))


def test_points_fall_in_the_cells_of_their_pixels() -> None:
    uv = np.array([[0.0, 0.0], [W - 0.5, H - 0.5], [W / 2, H / 2], [-1.0, 10.0], [10.0, H], [np.nan, 5.0]])
    centre = (GRID_ROWS // 2) * GRID_COLS + GRID_COLS // 2
    assert image_cells(uv, W, H).tolist() == [0, GRID_ROWS * GRID_COLS - 1, centre, -1, -1, -1]


def test_a_camera_seen_all_over_is_covered_and_one_seen_in_a_corner_is_not() -> None:
    # Camera 0: a keypoint at the centre of every cell; camera 1: all in the top-left cell; camera 2: none.
    u, v = np.meshgrid((np.arange(GRID_COLS) + 0.5) * W / GRID_COLS, (np.arange(GRID_ROWS) + 0.5) * H / GRID_ROWS)
    everywhere = np.stack([u.ravel(), v.ravel()], axis=1)
    corner = np.full_like(everywhere, 5.0)
    cams = [camera()] * 3
    xn = np.stack([cams[0].undistort_to_normalised(everywhere), cams[1].undistort_to_normalised(corner)])
    counts = cell_counts(np.array([0, 1]), xn, np.ones(xn.shape[:2]), cams, 0.6)
    assert counts.shape == (3, GRID_ROWS * GRID_COLS)
    assert counts[0].tolist() == [1] * GRID_ROWS * GRID_COLS and counts[1, 0] == GRID_ROWS * GRID_COLS
    share = covered_share(counts)
    assert share[0] == 1.0 and share[1] == pytest.approx(1 / (GRID_ROWS * GRID_COLS)) and np.isnan(share[2])


def test_keypoints_are_placed_where_the_distorted_image_shows_them() -> None:
    """Undistorted, a corner pixel of a barrel-distorted lens lies outside the image; the count puts it back
    in its corner cell."""
    model = camera([-0.3, 0.1, 0.0, 0.0])
    uv = np.array([[[10.0, 10.0]]])
    xn = model.undistort_to_normalised(uv)
    assert np.all(xn[0, 0] * 500.0 + [400.0, 300.0] < 0)  # through K alone it would fall outside
    counts = cell_counts(np.array([0]), xn, np.ones((1, 1)), [model], 0.6)
    assert counts[0, 0] == 1 and counts.sum() == 1


def test_keypoints_under_the_confidence_threshold_do_not_count() -> None:
    model = camera()
    xn = model.undistort_to_normalised(np.array([[[100.0, 100.0], [700.0, 500.0]]]))
    counts = cell_counts(np.array([0]), xn, np.array([[0.9, 0.5]]), [model], 0.6)
    assert counts.sum() == 1


def test_a_few_stray_keypoints_do_not_cover_a_cell() -> None:
    counts = np.zeros((1, GRID_ROWS * GRID_COLS), dtype=np.int64)
    counts[0, 0] = 1000
    counts[0, 1:4] = 2  # under 1 % of the camera's keypoints each
    counts[0, 4] = 20  # over it
    assert covered_share(counts)[0] == pytest.approx(2 / (GRID_ROWS * GRID_COLS))


def test_advice_only_for_a_camera_seen_over_too_little_of_its_view() -> None:
    low = coverage_advice(LOW_COVERAGE / 2)
    assert low is not None and f"{LOW_COVERAGE / 2:.0%}" in low and "walk through" in low
    assert coverage_advice(LOW_COVERAGE) is None and coverage_advice(0.9) is None
    assert coverage_advice(float("nan")) is None
