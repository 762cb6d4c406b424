"""api/camera_file.py: our JSON/YAML layout and OpenCV calibration files, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from edge_samples import EXTRINSICS, INTRINSICS

from api.camera_file import CameraFileError, load_camera_file, save_camera_file

K = np.asarray(INTRINSICS.K)
DIST = np.asarray(INTRINSICS.distortion)


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_our_layout_round_trips(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"cam{suffix}"
    save_camera_file(path, INTRINSICS, EXTRINSICS, sensor_id="cam_0")
    assert load_camera_file(path) == (INTRINSICS, EXTRINSICS)
    doc = json.loads(path.read_text()) if suffix == ".json" else yaml.safe_load(path.read_text())
    assert doc["sensor_id"] == "cam_0" and doc["intrinsics"]["distortion_model"] == "radtan"


def test_pose_is_optional(tmp_path: Path) -> None:
    path = tmp_path / "cam.yaml"
    save_camera_file(path, INTRINSICS)
    assert load_camera_file(path) == (INTRINSICS, None)


def test_the_simulators_camera_dict_is_our_layout(tmp_path: Path) -> None:
    doc = {"intrinsics": INTRINSICS.model_dump(), "T_world_camera": EXTRINSICS.T_world_camera}
    (tmp_path / "c.json").write_text(json.dumps(doc))
    assert load_camera_file(tmp_path / "c.json") == (INTRINSICS, EXTRINSICS)


@pytest.mark.parametrize("suffix", [".yml", ".json"])
def test_opencv_filestorage_files(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"calib{suffix}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", DIST.reshape(1, 5))
    fs.write("avg_reprojection_error", 0.31)
    fs.release()
    assert suffix == ".json" or path.read_text().startswith("%YAML")
    intrinsics, extrinsics = load_camera_file(path)
    assert extrinsics is None
    assert intrinsics.K == INTRINSICS.K
    assert intrinsics.distortion == pytest.approx(INTRINSICS.distortion)
    assert (intrinsics.width_px, intrinsics.height_px) == (640, 480)


CLASSIC_OPENCV_YAML = """%YAML:1.0
---
calibration_time: "Sat Dec 12 07:00:00 2026"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -0.1, 0.02, 0.001, -0.001, 0. ]
avg_reprojection_error: 0.31
"""


def test_classic_yaml_1_0_calibration_output(tmp_path: Path) -> None:
    (tmp_path / "out_camera_data.yml").write_text(CLASSIC_OPENCV_YAML)
    assert load_camera_file(tmp_path / "out_camera_data.yml") == (INTRINSICS, None)


def test_opencv_rational_model_with_zero_extras_is_radtan(tmp_path: Path) -> None:
    path = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.r_[DIST, 0.0, 0.0, 0.0])
    fs.release()
    assert load_camera_file(path)[0].distortion == pytest.approx(INTRINSICS.distortion)


def test_opencv_rational_model_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.r_[DIST, 0.1, 0.0, 0.0])
    fs.release()
    with pytest.raises(CameraFileError, match="distortion_coefficients.*radial-tangential"):
        load_camera_file(path)


def test_ros_style_rows_cols_data(tmp_path: Path) -> None:
    doc = {"image_width": 640, "image_height": 480,
           "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
           "distortion_model": "plumb_bob",
           "distortion_coefficients": {"rows": 1, "cols": 5, "data": DIST.tolist()},
           "T_world_camera": {"rows": 4, "cols": 4, "data": np.ravel(EXTRINSICS.T_world_camera).tolist()}}
    (tmp_path / "ros.yaml").write_text(yaml.safe_dump(doc))
    assert load_camera_file(tmp_path / "ros.yaml") == (INTRINSICS, EXTRINSICS)


@pytest.mark.parametrize(("content", "message"), [
    ({"intrinsics": {"width_px": 640, "height_px": 480}}, "intrinsics.K"),
    ({"intrinsics": {"K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "width_px": 640}},
     "intrinsics.height_px"),
    ({"intrinsics": {"K": [[500, 0, 320], [0, 500, 240]], "width_px": 640, "height_px": 480}},
     "intrinsics.K.*3×3"),
    ({"intrinsics": {"K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "width_px": -1, "height_px": 480}},
     "intrinsics.width_px"),
    ({"intrinsics": INTRINSICS.model_dump(),
      "T_world_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
     "T_world_camera.*orthonormal"),
    ({"camera_matrix": K.tolist(), "image_height": 480}, "image_width"),
    ({"camera_matrix": [[1, 2], [3, 4]], "image_width": 640, "image_height": 480}, "camera_matrix.*3×3"),
    ({"camera_matrix": K.tolist(), "image_width": 640.5, "image_height": 480}, "image_width.*integer"),
    ({"camera_matrix": K.tolist(), "image_width": float("inf"), "image_height": 480}, "image_width.*integer"),
    ({"camera_matrix": K.tolist(), "image_width": float("nan"), "image_height": 480}, "image_width.*integer"),
    ({"intrinsics": {**INTRINSICS.model_dump(), "distortion": [0.1, 0, 0, 0, 0, 0.2, 0, 0]}},
     "intrinsics.distortion.*past the fifth"),
    ({"lens": 1}, "'intrinsics'.*'camera_matrix'"),
])
def test_errors_name_the_field(tmp_path: Path, content: dict, message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    with pytest.raises(CameraFileError, match=message):
        load_camera_file(path)


def test_missing_and_unparsable_files(tmp_path: Path) -> None:
    with pytest.raises(CameraFileError, match="not found"):
        load_camera_file(tmp_path / "nope.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(CameraFileError, match="mapping"):
        load_camera_file(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("intrinsics: [1, 2\n")
    with pytest.raises(CameraFileError, match="neither JSON nor YAML"):
        load_camera_file(tmp_path / "broken.yaml")
    (tmp_path / "cv.yml").write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n")
    with pytest.raises(CameraFileError, match="camera_matrix"):
        load_camera_file(tmp_path / "cv.yml")
