"""The live map: clouds from the sockets integrated on the mapper's own thread, occlusion tests for
the fusion thread, snapshots (on request, on an interval, at shutdown) and the newest one loaded at
start. One lock guards the map; a cloud takes milliseconds, so the fusion thread never waits long.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session, sessionmaker

from api.camera import CameraModel
from api.messages import SemanticCloud
from api.semantics import CLASS_COLORS, INDOOR_CLASSES, N_CLASSES, TOP_K_CLASSES
from server.logs import kv
from server.mapping import persist
from server.mapping.occlusion import occluded
from server.mapping.ply import write_ply
from server.mapping.voxels import ScanUpdate, SemanticVoxelMap

log = logging.getLogger(__name__)

# Per-point probabilities below this (1/255 quantisation floor of the message) are not trusted
# more than the quantisation allows.
MIN_POINT_PROB = 0.5 / 255


def cloud_points(cloud: SemanticCloud) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera-frame points (N, 3) m and normalised class log-probabilities (N, C) of a cloud: the
    top classes with their probabilities, the rest of the mass spread evenly over the others."""
    n = len(cloud.xyz_q)
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, N_CLASSES))
    xyz = np.asarray(cloud.xyz_q, dtype=np.float64) * cloud.quantum_m
    ids = np.asarray(cloud.class_ids, dtype=np.int64)
    p_top = np.asarray(cloud.class_prob_q, dtype=np.float64) / 255.0
    rest = np.clip(1.0 - p_top.sum(axis=1, keepdims=True), 0.0, 1.0) / (N_CLASSES - TOP_K_CLASSES)
    p = np.broadcast_to(np.maximum(rest, MIN_POINT_PROB), (n, N_CLASSES)).copy()
    rows = np.repeat(np.arange(n), TOP_K_CLASSES)
    # A class listed twice keeps its largest probability.
    np.maximum.at(p, (rows, ids.ravel()), np.maximum(p_top.ravel(), MIN_POINT_PROB))
    return xyz, np.log(p / p.sum(axis=1, keepdims=True))


@dataclass
class MapStats:
    clouds: int = 0
    points: int = 0
    dropped: int = 0
    integrate_s: float = 0.0
    last_cloud_time_s: float | None = None


def occupied_voxels(vmap: SemanticVoxelMap) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float32]]:
    """Centres (N, 3) m, most likely class (N,) and its probability (N,) of a map's occupied voxels."""
    occ = np.flatnonzero(vmap.occupied())
    lp = vmap.logp[occ]
    return vmap.centers_m(occ), lp.argmax(axis=1), np.exp(lp.max(axis=1))


def ply_of(centers_m: NDArray[np.float64], cls: NDArray[np.int64]) -> bytes:
    """Voxel centres coloured by class (api.semantics colours) as a binary PLY."""
    return write_ply(centers_m, np.asarray(CLASS_COLORS, np.uint8)[cls], cls)


class MappingService:
    """Owns the map. `submit` from the event loop; `occlusion` from the fusion thread."""

    def __init__(self, vmap: SemanticVoxelMap | None = None,
                 session_factory: sessionmaker[Session] | None = None, queue_len: int = 16,
                 autosave_s: float = 0.0,
                 cameras: Callable[[], Mapping[str, CameraModel]] | None = None) -> None:
        self.map = vmap or SemanticVoxelMap()
        self.lock = threading.Lock()
        self.stats = MapStats()
        self._factory = session_factory
        self._queue: queue.Queue[tuple[SemanticCloud, NDArray[np.float64]] | None] = queue.Queue(queue_len)
        self._autosave_s = autosave_s
        self._cameras = cameras or (lambda: {})
        self._thread: threading.Thread | None = None
        self._dirty = False
        self._version = 0

    @property
    def version(self) -> tuple[int, int, int]:
        """Changes whenever the map does — a cloud integrated, a snapshot loaded, voxels added (a
        prior import) — and costs nothing to read: views compare it to know when to redraw."""
        return self._version, id(self.map), self.map.n_voxels

    @property
    def voxel_m(self) -> float:
        return self.map.voxel_m

    # ---- lifecycle ----------------------------------------------------------------------------
    def start(self, load_latest: bool = True) -> None:
        if load_latest and self._factory is not None:
            loaded = persist.load_snapshot(self._factory)
            if loaded is not None:
                with self.lock:
                    self.map = loaded
                    self._version += 1
                log.info(kv("map_loaded", voxels=loaded.n_voxels))
        self._thread = threading.Thread(target=self._run, name="mapper", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._put(None)
            self._thread.join(timeout=10.0)
            self._thread = None
        if self._factory is not None and self._dirty:
            self.snapshot("shutdown")

    # ---- clouds --------------------------------------------------------------------------------
    def submit(self, cloud: SemanticCloud, T_world_camera: NDArray[np.float64]) -> None:
        """Queue a cloud for the mapper thread; the oldest waiting one is dropped when full."""
        self._put((cloud, np.asarray(T_world_camera, dtype=np.float64)))

    def _put(self, item: tuple[SemanticCloud, NDArray[np.float64]] | None) -> None:
        while True:
            try:
                self._queue.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.dropped += 1
                except queue.Empty:
                    pass

    def integrate(self, cloud: SemanticCloud, T_world_camera: NDArray[np.float64]) -> ScanUpdate:
        xyz_cam, logp = cloud_points(cloud)
        xyz_world = xyz_cam @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
        t0 = time.perf_counter()
        with self.lock:
            update = self.map.integrate(T_world_camera[:3, 3], xyz_world, logp)
        self.stats.integrate_s += time.perf_counter() - t0
        self.stats.clouds += 1
        self._version += 1
        self.stats.points += update.n_points
        self.stats.last_cloud_time_s = cloud.capture_time_s
        self._dirty = True
        return update

    def _run(self) -> None:
        next_save = time.monotonic() + self._autosave_s if self._autosave_s > 0 else float("inf")
        while True:
            timeout = max(0.05, next_save - time.monotonic()) if next_save < float("inf") else None
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = ()  # type: ignore[assignment]
            if item is None:
                return
            if item:
                try:
                    self.integrate(*item)
                except Exception:  # a bad cloud must not stop the mapper
                    log.exception(kv("cloud_integration_failed"))
            if time.monotonic() >= next_save:
                next_save = time.monotonic() + self._autosave_s
                if self._dirty and self._factory is not None:
                    self.snapshot("autosave")

    # ---- occlusion -----------------------------------------------------------------------------
    def occlusion(self, sensor_id: str, xyz_world_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """server.fusion.feedback.OcclusionTest: (T, 17, 3) joints -> (T, 17) hidden from the sensor."""
        camera = self._cameras().get(sensor_id)
        if camera is None:
            return np.zeros(xyz_world_m.shape[:-1], bool)
        with self.lock:
            return occluded(self.map, camera.center_world_m, xyz_world_m)

    # ---- snapshots and views ---------------------------------------------------------------------
    def snapshot(self, name: str) -> int:
        if self._factory is None:
            raise RuntimeError("no store to save the map in")
        with self.lock:
            blob_map = persist.from_blob(persist.to_blob(self.map))  # a consistent copy, saved unlocked
        snapshot_id = persist.save_snapshot(self._factory, blob_map, name)
        self._dirty = False
        log.info(kv("map_snapshot", id=snapshot_id, name=name, voxels=blob_map.n_voxels))
        return snapshot_id

    def restore(self, snapshot_id: int) -> bool:
        if self._factory is None:
            return False
        loaded = persist.load_snapshot(self._factory, snapshot_id)
        if loaded is None:
            return False
        with self.lock:
            self.map = loaded
            self._version += 1
        return True

    def occupied_voxels(self) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float32]]:
        """Centres (N, 3) m, classes (N,) and class confidence (N,) of the occupied voxels."""
        with self.lock:
            return occupied_voxels(self.map)

    def export_ply(self) -> bytes:
        return ply_of(*self.occupied_voxels()[:2])

    def snapshot_ply(self, snapshot_id: int) -> bytes | None:
        """A stored snapshot's occupied voxels as PLY (the live map is untouched); None if unknown."""
        if self._factory is None:
            return None
        loaded = persist.load_snapshot(self._factory, snapshot_id)
        return None if loaded is None else ply_of(*occupied_voxels(loaded)[:2])

    def class_counts(self) -> dict[str, int]:
        _, cls, _ = self.occupied_voxels()
        counts = np.bincount(cls, minlength=N_CLASSES)
        return {INDOOR_CLASSES[i]: int(c) for i, c in enumerate(counts) if c}
