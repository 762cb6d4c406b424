"""BlazePose landmark model I/O and the crop geometry."""

from __future__ import annotations

import numpy as np
import pytest

from edge_client.perception.pose_model import (
    BLAZEPOSE_TO_COCO17,
    CROP_SIZE,
    HEATMAP_SIZE,
    N_LANDMARKS,
    PoseModel,
    crop_batch,
    roi_affines,
)


@pytest.fixture(scope="module")
def model() -> PoseModel:
    return PoseModel()


@pytest.mark.parametrize("n", [0, 1, 3])
def test_model_io_shapes(model: PoseModel, n: int) -> None:
    inp = model.session.get_inputs()[0]
    assert inp.shape[1:] == [CROP_SIZE, CROP_SIZE, 3]
    out = model.run(np.zeros((n, CROP_SIZE, CROP_SIZE, 3), np.float32))
    assert out.heatmaps.shape == (n, N_LANDMARKS, HEATMAP_SIZE, HEATMAP_SIZE)
    assert out.landmarks_crop.shape == (n, N_LANDMARKS, 2)
    assert out.visibility.shape == (n, N_LANDMARKS) and out.presence.shape == (n,)
    if n:
        assert 0.0 <= out.heatmaps.min() and out.heatmaps.max() <= 1.0  # after the sigmoid
        assert out.presence.max() < 0.5  # a black crop holds nobody


def test_coco_mapping_is_the_documented_one() -> None:
    assert len(BLAZEPOSE_TO_COCO17) == 17
    assert BLAZEPOSE_TO_COCO17[5:7] == (11, 12) and BLAZEPOSE_TO_COCO17[-2:] == (27, 28)


def test_crop_samples_the_rotated_roi() -> None:
    # A bright dot at a known image pixel must appear where the ROI affine says.
    img = np.zeros((480, 640, 3), np.uint8)
    A = roi_affines(np.array([[320.0, 240.0]]), np.array([200.0]), np.array([0.7]))
    target_crop = np.array([60.0, 190.0])
    p = A[0, :, :2] @ target_crop + A[0, :, 2]
    x, y = np.rint(p).astype(int)
    img[y - 1 : y + 2, x - 1 : x + 2] = 255
    crop = crop_batch(img, A)[0, ..., 0]
    yy, xx = np.unravel_index(np.argmax(crop), crop.shape)
    assert abs(xx - target_crop[0]) <= 1.5 and abs(yy - target_crop[1]) <= 1.5
    # Crop centre lands on the ROI centre.
    c = A[0, :, :2] @ np.full(2, (CROP_SIZE - 1) / 2) + A[0, :, 2]
    np.testing.assert_allclose(c, [320.0, 240.0])


def test_shipped_graph_is_pruned_to_the_outputs_we_read(model: PoseModel) -> None:
    import hashlib

    from edge_client.perception.pose_model import MODELS_DIR, POSE_FILE

    # onnxruntime runs every node whatever outputs are asked for: the segmentation decoder must
    # not be in the graph (models/build.sh, fix 3), and the file is the one SHA256SUMS names.
    assert sorted(o.name for o in model.session.get_outputs()) == sorted(model.outputs)
    sums = dict(line.split()[::-1] for line in (MODELS_DIR / "SHA256SUMS").read_text().splitlines())
    assert hashlib.sha256((MODELS_DIR / POSE_FILE).read_bytes()).hexdigest() == sums[POSE_FILE]
