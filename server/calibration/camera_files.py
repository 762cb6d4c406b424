"""Camera files over REST: export one camera, import one or many as a new calibration version.

Export (`GET /api/v1/cameras/{id}/file?format=json|yaml`) writes our layout (api/camera_file.py):
`sensor_id`, `intrinsics` and the active `T_world_camera`.

Import (`POST /api/v1/cameras/import`, admin; the request body is the file's text) accepts

- one camera in any layout `api.camera_file.load_camera_file` reads — ours (JSON or YAML) or
  OpenCV's calibration output (cv2.FileStorage `%YAML:1.0`, its JSON, ROS `{rows, cols, data}`).
  Its sensor id comes from the file's `sensor_id`, else from the `sensor_id` query parameter;
- many cameras in our layout under one key::

      cameras:
        - sensor_id: cam0
          intrinsics: {K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], distortion: [...], width_px: 1280, height_px: 720}
          T_world_camera: [[...], [...], [...], [0, 0, 0, 1]]   # optional, metres, OpenCV axes
        - sensor_id: cam1
          ...

  (`cameras` may also be a mapping {sensor id: camera}).

Every camera must be a registered sensor. Intrinsics replace the stored ones; the poses present
become one new calibration version (the active set with those cameras replaced), made active.
Nothing is stored when any camera of the file is invalid.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml
from sqlalchemy.orm import Session

from api.camera import Extrinsics, Intrinsics
from api.camera_file import CameraFileError, load_camera_file, save_camera_file
from server.store.calibrations import active_extrinsics, create_calibration_version
from server.store.cameras import upsert_camera
from server.store.models import SensorRow

FileFormat = Literal["json", "yaml"]
MEDIA_TYPE: dict[str, str] = {"json": "application/json", "yaml": "application/yaml"}


@dataclass(frozen=True)
class CameraFileEntry:
    """One camera read from an imported file."""

    sensor_id: str
    intrinsics: Intrinsics
    extrinsics: Extrinsics | None


def export_camera_file(sensor_id: str, intrinsics: Intrinsics, extrinsics: Extrinsics | None,
                       fmt: FileFormat) -> str:
    """The text of one camera's file in our layout (the same writer as `save_camera_file`)."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"camera.{fmt}"
        save_camera_file(p, intrinsics, extrinsics, sensor_id=sensor_id)
        return p.read_text(encoding="utf-8")


def _load_text(text: str, name: str) -> tuple[Intrinsics, Extrinsics | None]:
    """load_camera_file on text (its parser and field-naming errors, with `name` as the file)."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "upload"  # not `name`: it holds the file's own sensor id, which may be no file name
        p.write_text(text, encoding="utf-8")
        try:
            return load_camera_file(p)
        except CameraFileError as e:
            raise CameraFileError(str(e).replace(str(p), name, 1)) from None


def parse_camera_files(text: str, sensor_id: str | None = None) -> list[CameraFileEntry]:
    """The cameras of an imported file (see the module docstring). Raises CameraFileError naming
    the camera and field at fault."""
    doc: Any = None
    if not (text.lstrip().startswith("%YAML") or "opencv-matrix" in text):
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise CameraFileError(f"upload: neither JSON nor YAML: {e}") from None
    if isinstance(doc, dict) and "cameras" in doc:
        cams = doc["cameras"]
        if isinstance(cams, dict):
            cams = [{"sensor_id": sid, **c} if isinstance(c, dict) else c for sid, c in cams.items()]
        if not isinstance(cams, list) or not cams:
            raise CameraFileError("upload: field 'cameras' must be a non-empty list or mapping of cameras")
        out = []
        for i, cam in enumerate(cams):
            if not isinstance(cam, dict) or not isinstance(cam.get("sensor_id"), str):
                raise CameraFileError(f"upload: cameras[{i}]: missing field 'sensor_id'")
            intr, extr = _load_text(json.dumps(cam), f"cameras[{i}] ({cam['sensor_id']})")
            out.append(CameraFileEntry(cam["sensor_id"], intr, extr))
        ids = [c.sensor_id for c in out]
        dup = sorted({s for s in ids if ids.count(s) > 1})
        if dup:
            raise CameraFileError(f"upload: cameras listed more than once: {dup}")
        return out
    intr, extr = _load_text(text, "upload")
    sid = doc.get("sensor_id") if isinstance(doc, dict) else None
    sid = sid if isinstance(sid, str) else sensor_id
    if sid is None:
        raise CameraFileError("upload: the file names no 'sensor_id'; pass the sensor_id query parameter")
    return [CameraFileEntry(sid, intr, extr)]


class UnknownCamerasError(LookupError):
    """Cameras of an imported file that are not registered sensors."""


def import_cameras(session: Session, entries: list[CameraFileEntry]) -> int | None:
    """Store the entries (intrinsics; the poses as one new active calibration version). Returns the
    new version (None when the file had no poses). Raises UnknownCamerasError before storing anything."""
    unknown = sorted(e.sensor_id for e in entries if session.get(SensorRow, e.sensor_id) is None)
    if unknown:
        raise UnknownCamerasError(unknown)
    for e in entries:
        upsert_camera(session, e.sensor_id, intrinsics=e.intrinsics)
    poses = {e.sensor_id: e.extrinsics for e in entries if e.extrinsics is not None}
    if not poses:
        return None
    _, current = active_extrinsics(session)
    row = create_calibration_version(session, {**current, **poses}, source="import",
                                     note=f"POST /cameras/import: {sorted(poses)}")
    return int(row.version)
