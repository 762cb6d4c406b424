"""Camera files: a sensor's lens (and optionally its rough pose) on disk, read by both sides.

Two layouts are accepted:

- ours (JSON or YAML)::

      sensor_id: cam0            # optional
      intrinsics:
        K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        distortion_model: radtan
        distortion: [k1, k2, p1, p2, k3]
        width_px: 1280
        height_px: 720
      T_world_camera: 4×4        # optional, metres, OpenCV camera convention

- OpenCV's calibration output (`camera_matrix`, `distortion_coefficients`, `image_width`,
  `image_height`), as written by cv2.FileStorage (`%YAML:1.0` with `!!opencv-matrix`, or its JSON),
  and the same keys with `{rows, cols, data}` matrices (ROS camera_calibration YAML). An optional
  `T_world_camera` matrix is read too.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from pydantic import ValidationError

from api.camera import Extrinsics, Intrinsics

# Radial-tangential takes k1, k2, p1, p2, k3; OpenCV's rational/thin-prism models append more.
_RADTAN_COEFFS = 5


class CameraFileError(ValueError):
    """A camera file that cannot be read; the message names the file and the offending field."""


def load_camera_file(path: str | Path) -> tuple[Intrinsics, Extrinsics | None]:
    """Intrinsics and, when the file has one, the T_world_camera pose of a camera file."""
    p = Path(path)
    if not p.is_file():
        raise CameraFileError(f"{p}: camera file not found")
    text = p.read_text(encoding="utf-8", errors="replace")
    if text.lstrip().startswith("%YAML") or "opencv-matrix" in text:
        return _load_opencv_filestorage(p)
    try:
        doc = yaml.safe_load(text)  # YAML is a superset of JSON: one parser for both
    except yaml.YAMLError as e:
        raise CameraFileError(f"{p}: neither JSON nor YAML: {e}") from None
    if not isinstance(doc, dict):
        raise CameraFileError(f"{p}: expected a mapping at the top level, got {type(doc).__name__}")
    if "intrinsics" in doc:
        return _from_ours(p, doc)
    if "camera_matrix" in doc:
        return _from_opencv_mapping(p, doc)
    raise CameraFileError(f"{p}: missing field 'intrinsics' (our layout) or 'camera_matrix' (OpenCV layout)")


def save_camera_file(
    path: str | Path,
    intrinsics: Intrinsics,
    extrinsics: Extrinsics | None = None,
    sensor_id: str | None = None,
) -> None:
    """Write our layout: JSON when the suffix is .json, YAML otherwise."""
    p = Path(path)
    doc: dict[str, Any] = {}
    if sensor_id is not None:
        doc["sensor_id"] = sensor_id
    doc["intrinsics"] = intrinsics.model_dump(mode="json")
    if extrinsics is not None:
        doc["T_world_camera"] = extrinsics.T_world_camera
    if p.suffix.lower() == ".json":
        p.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    else:
        p.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")


def _from_ours(p: Path, doc: dict[str, Any]) -> tuple[Intrinsics, Extrinsics | None]:
    raw = doc["intrinsics"]
    if not isinstance(raw, dict):
        raise CameraFileError(f"{p}: field 'intrinsics' must be a mapping")
    for name in ("K", "width_px", "height_px"):
        if name not in raw:
            raise CameraFileError(f"{p}: missing field 'intrinsics.{name}'")
    intrinsics = _validated(p, Intrinsics, raw, "intrinsics")
    return intrinsics, _extrinsics(p, doc.get("T_world_camera"))


def _from_opencv_mapping(p: Path, doc: dict[str, Any]) -> tuple[Intrinsics, Extrinsics | None]:
    K = _matrix_of(p, doc, "camera_matrix", (3, 3))
    dist = _matrix_of(p, doc, "distortion_coefficients", None) if "distortion_coefficients" in doc else None
    width, height = _int_of(p, doc.get("image_width"), "image_width"), _int_of(
        p, doc.get("image_height"), "image_height")
    T = _matrix_of(p, doc, "T_world_camera", (4, 4)) if "T_world_camera" in doc else None
    return _opencv_result(p, K, dist, width, height, T)


def _load_opencv_filestorage(p: Path) -> tuple[Intrinsics, Extrinsics | None]:
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise CameraFileError(f"{p}: OpenCV cannot parse it: {e.err}") from None
    try:
        if not fs.isOpened():
            raise CameraFileError(f"{p}: OpenCV cannot open it")

        def mat(name: str) -> np.ndarray | None:
            node = fs.getNode(name)
            return None if node.empty() else node.mat()

        def num(name: str) -> Any:
            node = fs.getNode(name)
            return None if node.empty() else node.real()

        K = mat("camera_matrix")
        if K is None:
            raise CameraFileError(f"{p}: missing field 'camera_matrix'")
        if K.shape != (3, 3):
            raise CameraFileError(f"{p}: field 'camera_matrix' must be 3×3, got {K.shape}")
        T = mat("T_world_camera")
        if T is not None and T.shape != (4, 4):
            raise CameraFileError(f"{p}: field 'T_world_camera' must be 4×4, got {T.shape}")
        width = _int_of(p, num("image_width"), "image_width")
        height = _int_of(p, num("image_height"), "image_height")
        return _opencv_result(p, K, mat("distortion_coefficients"), width, height, T)
    finally:
        fs.release()


def _opencv_result(
    p: Path, K: np.ndarray, dist: np.ndarray | None, width: int, height: int, T: np.ndarray | None
) -> tuple[Intrinsics, Extrinsics | None]:
    d = [] if dist is None else np.asarray(dist, dtype=np.float64).ravel().tolist()
    if any(v != 0 for v in d[_RADTAN_COEFFS:]):
        raise CameraFileError(
            f"{p}: field 'distortion_coefficients' has {len(d)} non-zero entries; only radial-tangential "
            f"(k1, k2, p1, p2[, k3]) is supported")
    raw = {"K": np.asarray(K, dtype=np.float64).tolist(), "distortion": d[:_RADTAN_COEFFS],
           "width_px": width, "height_px": height}
    intrinsics = _validated(p, Intrinsics, raw, "intrinsics")
    return intrinsics, _extrinsics(p, None if T is None else np.asarray(T, dtype=np.float64).tolist())


def _matrix_of(p: Path, doc: dict[str, Any], name: str, shape: tuple[int, int] | None) -> np.ndarray:
    node = doc[name]
    try:
        if isinstance(node, dict):  # {rows, cols, data} (ROS, or OpenCV's JSON with type_id)
            if "data" not in node:
                raise CameraFileError(f"{p}: missing field '{name}.data'")
            arr = np.asarray(node["data"], dtype=np.float64)
            if "rows" in node and "cols" in node:
                arr = arr.reshape(int(node["rows"]), int(node["cols"]))
        else:
            arr = np.asarray(node, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CameraFileError(f"{p}: field '{name}' is not a numeric matrix: {e}") from None
    if shape is not None:
        if arr.size == shape[0] * shape[1] and arr.ndim == 1:
            arr = arr.reshape(shape)
        if arr.shape != shape:
            raise CameraFileError(f"{p}: field '{name}' must be {shape[0]}×{shape[1]}, got {arr.shape}")
    return arr


def _int_of(p: Path, value: Any, name: str) -> int:
    if value is None:
        raise CameraFileError(f"{p}: missing field '{name}'")
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CameraFileError(f"{p}: field '{name}' must be a positive integer, got {value!r}") from None
    if not math.isfinite(f) or f != int(f) or f <= 0:
        raise CameraFileError(f"{p}: field '{name}' must be a positive integer, got {value!r}")
    return int(f)


def _extrinsics(p: Path, T: Any) -> Extrinsics | None:
    if T is None:
        return None
    return _validated(p, Extrinsics, {"T_world_camera": T}, "")


def _validated(p: Path, cls: type[Any], raw: dict[str, Any], prefix: str) -> Any:
    try:
        return cls.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(x) for x in first["loc"] if not isinstance(x, int))
        field = ".".join(x for x in (prefix, loc) if x) or "T_world_camera"
        raise CameraFileError(f"{p}: field '{field}': {first['msg']}") from None
