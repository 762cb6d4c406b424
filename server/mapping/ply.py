"""Point clouds as PLY: binary little-endian export with colour and class, ASCII/binary import."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
              "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2",
              "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8"}


class PlyError(ValueError):
    """Bytes that are not a PLY point cloud we can read."""


def write_ply(xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8], label: NDArray[np.integer]) -> bytes:
    """Binary PLY of points xyz_m (N, 3) with colours rgb (N, 3) and a class `label` (N,)."""
    n = xyz_m.shape[0]
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                   ("label", "u1")])
    v = np.empty(n, dt)
    v["x"], v["y"], v["z"] = xyz_m[:, 0], xyz_m[:, 1], xyz_m[:, 2]
    v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    v["label"] = label
    header = ("ply\nformat binary_little_endian 1.0\ncomment smartedge semantic voxel map, world frame, m\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar label\n"
              "end_header\n")
    return header.encode() + v.tobytes()


def read_ply(data: bytes) -> tuple[NDArray[np.float64], NDArray[np.int64] | None]:
    """Vertices xyz (N, 3) and, when present, a per-vertex `label`/`class` (N,) of a PLY file."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyError("not a PLY file (no 'ply' magic or 'end_header')")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, n, props, in_vertex, before = "", 0, [], False, 0
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n = int(parts[2])
            elif n == 0:
                before += 1
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise PlyError(f"unsupported vertex property {' '.join(parts[1:])!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if before:
        raise PlyError("the vertex element must come first")
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise PlyError("vertices need x, y and z")
    if fmt == "ascii":
        text = data[body_start:].decode("ascii").split()
        table = np.array(text[: n * len(props)], dtype=np.float64).reshape(n, len(props))
        cols = {name: table[:, i] for i, name in enumerate(names)}
    elif fmt == "binary_little_endian":
        dt = np.dtype(props)
        if len(data) - body_start < n * dt.itemsize:
            raise PlyError(f"{n} vertices announced, file is shorter")
        v = np.frombuffer(data, dt, count=n, offset=body_start)
        cols = {name: v[name].astype(np.float64) for name in names}
    else:
        raise PlyError(f"unsupported PLY format {fmt!r}")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    lab = cols.get("label", cols.get("class"))
    return xyz, None if lab is None else lab.astype(np.int64)
