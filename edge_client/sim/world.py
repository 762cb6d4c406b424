"""The simulated world: a scene, its people and its cameras, as pure functions of (seed, t)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge_client.sim.bodies import PoseParams, body_height_m, pose_joints, sample_bones, stride_length_m
from edge_client.sim.motion import MotionPlans
from edge_client.sim.observe import NoiseModel, SimObservation, observe_frame
from edge_client.sim.scenes import Scene, SimCamera, default_data_dir, lab_scene, room_scene

SCENES = ("room", "lab")
DEFAULT_ROOM_CAMERAS = 8


class World:
    """A deterministic simulated space with `n_persons` people, identical in every process.

    scene: "room" (6 × 8 × 2.8 m, `n_cameras` 1–16 wall cameras, default 8, furniture, seats) or
    "lab" (the 20-camera layout of `data_dir/bonn_lab`, first `n_cameras`, default all).
    data_dir: the shared data folder (default ../shared/data next to the repository).
    sit_fraction: share of people who sometimes sit down (room seats only).
    Times `t_s` are seconds since the world's start; negative times are clamped to 0.
    """

    def __init__(
        self,
        scene: str = "room",
        n_persons: int = 4,
        seed: int = 0,
        *,
        n_cameras: int | None = None,
        data_dir: str | Path | None = None,
        noise: NoiseModel | None = None,
        sit_fraction: float = 0.34,
    ) -> None:
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}; expected one of {SCENES}")
        if n_persons < 0:
            raise ValueError("n_persons must be ≥ 0")
        if seed < 0:
            raise ValueError("seed must be ≥ 0 (it seeds numpy SeedSequences)")
        self.seed = int(seed)
        self.n_persons = n_persons
        self.noise = noise or NoiseModel()
        self.data_dir = Path(data_dir) if data_dir is not None else default_data_dir()
        if scene == "room":
            n = DEFAULT_ROOM_CAMERAS if n_cameras is None else n_cameras
            self.scene: Scene = room_scene(n, self.data_dir)
        else:
            if not (self.data_dir / "bonn_lab" / "camera_extrinsics_reference.yaml").is_file():
                raise FileNotFoundError(f"lab scene needs {self.data_dir / 'bonn_lab'}")
            self.scene = lab_scene(self.data_dir, n_cameras)
        self.cameras: dict[str, SimCamera] = self.scene.cameras
        rng = np.random.default_rng([self.seed, 0xB0D])
        self.bone_lengths_m = sample_bones(rng, n_persons)  # (P, 18), ordered as api.joints.BONES
        self.heights_m = body_height_m(self.bone_lengths_m)  # (P,)
        self._stride_m = stride_length_m(self.bone_lengths_m)
        sitter = rng.random(n_persons) < sit_fraction
        self.person_ids: NDArray[np.int64] = np.arange(n_persons, dtype=np.int64)
        self._plans = MotionPlans(self.scene, n_persons, self.seed, sitter)
        self._cache: tuple[float, NDArray[np.float64]] | None = None
        # Joints at (t, t − exposure) per frame time, computed ahead in batches by `prefetch`.
        self._frame_joints: dict[float, NDArray[np.float64]] = {}

    @property
    def boxes_m(self) -> NDArray[np.float64]:
        """Furniture boxes (B, 6): xmin, ymin, zmin, xmax, ymax, zmax, world metres."""
        return self.scene.boxes_m

    def pose_params(self, t_s: float | list[float]) -> PoseParams:
        """Per-person floor position, heading, speed, gait phase and sit state at t_s (P,), or at
        several times (T·P,), time-major."""
        if self.n_persons == 0:
            e = np.zeros(0)
            return PoseParams(np.zeros((0, 2)), e, e, e, e)
        xy, heading, speed, dist, sit = self._plans.state(t_s)
        n_t = xy.shape[0] // self.n_persons
        phase = 2.0 * np.pi * dist / np.tile(self._stride_m, n_t)
        return PoseParams(xy, heading, speed, phase, sit)

    def joints_world_m(self, t_s: float) -> NDArray[np.float64]:
        """BODY19 joints xyz_world_m (P, 19, 3) at t_s, rows in `person_ids` order (z up, floor 0)."""
        if self._cache is not None and self._cache[0] == t_s:
            return self._cache[1].copy()
        X = pose_joints(self.bone_lengths_m, self.pose_params(t_s))
        self._cache = (t_s, X)
        return X.copy()

    def observe(self, camera_id: str, t_s: float, frame_index: int) -> SimObservation:
        """Detector output and ground truth of camera `camera_id` for the frame at t_s.

        frame_index (≥ 0) seeds the frame's noise together with the world seed and the camera
        index, so the same (camera, frame) always gives the same detections.
        """
        cam = self._camera(camera_id)
        if frame_index < 0:
            raise ValueError("frame_index must be ≥ 0")
        P = self.n_persons
        both = self._frame_joints.pop(t_s, None)
        if both is None:
            both = self._exposure_joints([t_s])[0]
        X, X_prev = both[:P], both[P:]
        return observe_frame(
            cam, t_s, frame_index, X, X_prev, self.person_ids, self.occluders_at(t_s), self.seed, self.noise
        )

    def prefetch(self, times_s: list[float]) -> None:
        """Compute the joints of the frames at `times_s` in one batch; `observe` at exactly those
        times then takes them instead of computing its own (the world is a pure function of t, so
        this changes no output). One batch of 30 frames costs about what 3 single frames do.
        Unused entries are dropped at the next prefetch."""
        self._frame_joints = dict(zip(times_s, self._exposure_joints(times_s), strict=True))

    def _exposure_joints(self, times_s: list[float]) -> list[NDArray[np.float64]]:
        """Per time: BODY19 joints (2P, 19, 3), rows 0…P−1 at t, P…2P−1 at t − exposure (blur)."""
        P = len(self.person_ids)
        queries = [q for t in times_s for q in (t, t - self.noise.exposure_s)]
        X = pose_joints(np.tile(self.bone_lengths_m, (len(queries), 1)), self.pose_params(queries))
        return [X[2 * P * i: 2 * P * (i + 1)] for i in range(len(times_s))]

    def occluders_at(self, t_s: float) -> NDArray[np.float64]:
        """Boxes (B, 6) that hide people from the cameras at t_s (static here; moving in subclasses)."""
        return self.scene.boxes_m

    def camera_file_dict(self, camera_id: str) -> dict[str, Any]:
        """Content of a camera file for `camera_id`: {"intrinsics": …, "T_world_camera": 4×4 list}."""
        cam = self._camera(camera_id)
        return {"intrinsics": cam.intrinsics.model_dump(), "T_world_camera": cam.T_world_camera.tolist()}

    def _camera(self, camera_id: str) -> SimCamera:
        try:
            return self.cameras[camera_id]
        except KeyError:
            have = ", ".join(self.cameras)
            raise KeyError(f"unknown camera {camera_id!r}; this world has {have}") from None
