"""REST bodies of the backend (`/api/v1/...`). Socket messages live in api/messages.py."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from api.camera import Extrinsics, Intrinsics
from api.messages import Capability, Encoding, Finite, SensorId, SensorKind


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SensorCreate(_Body):
    """Register a sensor (admin). The plain token is returned once and stored only hashed."""

    sensor_id: SensorId
    kind: SensorKind = SensorKind.static
    token: str | None = Field(default=None, min_length=16, max_length=256,
                              description="choose the token yourself; generated when omitted")


class SensorCreated(_Body):
    sensor_id: SensorId
    token: str


class SensorInfo(_Body):
    """Live state of one sensor as the backend sees it."""

    sensor_id: SensorId
    kind: SensorKind
    connected: bool
    encoding: Encoding | None = None
    capabilities: list[Capability] = Field(default_factory=list)
    percepts_per_s: float = 0.0
    persons_per_s: float = 0.0
    fps_reported: float = 0.0
    last_capture_time_s: float | None = None
    bytes_up_per_s: float = 0.0
    bytes_down_per_s: float = 0.0
    feedback_delay_s: float | None = Field(default=None, description="as measured by the sensor")
    latency_ms: float | None = Field(default=None, description="capture → feedback arrival, server view")
    sensor_latency_ms: float | None = Field(default=None, description="capture → sent, as the sensor reports")
    sensor_dropped_frames: int = Field(default=0, description="frames the sensor could not process in time")
    percepts_total: int = 0
    errors_total: int = 0
    dropped_total: int = 0
    last_error: str | None = None


class CameraInfo(_Body):
    """A camera's intrinsics and its active extrinsics."""

    sensor_id: SensorId
    intrinsics: Intrinsics | None = None
    extrinsics: Extrinsics | None = None
    calibration_version: int | None = Field(default=None, description="version the extrinsics come from")


class CameraUpdate(_Body):
    """PUT body: set intrinsics and/or extrinsics. New extrinsics create a calibration version."""

    intrinsics: Intrinsics | None = None
    extrinsics: Extrinsics | None = None


class Person3D(_Body):
    """A fused, tracked person in the world frame."""

    track_id: int
    joints_xyz_m: Annotated[list[list[Finite] | None], Field(
        description="shape (19, 3): COCO-17 + neck + pelvis, world frame, metres; null = unknown")]
    joint_sigma_m: list[float | None] = Field(
        default_factory=list, description="shape (19,): sqrt of the largest covariance eigenvalue, m")
    velocity_mps: list[Finite] = Field(default_factory=list, description="pelvis velocity, m/s")
    age_frames: int = 0


class SceneState(_Body):
    """The current fused scene."""

    frameset_id: int
    capture_time_s: float | None
    fusion_ms: float | None = Field(default=None, description="wall time of the pipeline for this frameset")
    fusion_cpu_ms: float | None = Field(
        default=None, description="the pipeline thread's CPU time for it (wall minus waiting for a core)")
    persons: list[Person3D]
    sensors_in_frameset: list[SensorId] = Field(default_factory=list)
    source_frame: int | None = Field(
        default=None, description="recording frame of the views (e.g. Shelf frame) when replaying")


class Health(_Body):
    status: str
    version: str
    protocol_version: int
    uptime_s: float
    database: str
    sensors_connected: int


class PerceptsAccepted(_Body):
    accepted: bool
    frameset_id: int | None = None


class CalibrationVersionInfo(_Body):
    version: int
    source: str
    created_at: str
    active: bool
    residual_px: float | None = None
    note: str | None = None
    extrinsics: dict[str, Extrinsics]


class ApiError(_Body):
    detail: str


class MapInfo(_Body):
    """The semantic voxel map at a glance."""

    voxel_m: float
    voxels: int = Field(description="voxels stored (occupied, free and undecided)")
    occupied: int
    prior: int = Field(description="voxels of the imported building (always occupied)")
    bounds_min_m: list[float] | None = Field(default=None, description="world frame, occupied voxels")
    bounds_max_m: list[float] | None = None
    classes: dict[str, int] = Field(default_factory=dict, description="occupied voxels per most likely class")
    class_names: list[str] = Field(default_factory=list, description="the class set, in id order")
    clouds_integrated: int = 0
    points_integrated: int = 0
    clouds_dropped: int = 0


class MapSnapshotCreate(_Body):
    name: str = Field(default="manual", min_length=1, max_length=128)


class MapSnapshotInfo(_Body):
    id: int
    name: str
    created_at: str
    meta: dict[str, object] = Field(default_factory=dict)


class FloorMapPrior(_Body):
    """Import the empty building from a 2D floor map (ROS map_server YAML + image on the server)."""

    map_yaml_path: str = Field(max_length=1024)
    wall_height_m: float = Field(default=3.2, gt=0, le=20)
    T_world_map: list[list[float]] | None = Field(
        default=None, description="3×3 2D rigid transform map → world xy; identity when omitted")
    with_floor: bool = True


class PriorImported(_Body):
    voxels: int


class CalibrationRunCreate(_Body):
    """Start a calibration run on the live streams (admin)."""

    height_min_m: Annotated[float, Field(gt=0.5, le=2.5)] = Field(
        default=1.70, description="expected person height range, lower end, m")
    height_max_m: Annotated[float, Field(gt=0.5, le=2.5)] = Field(default=2.00, description="upper end, m")
    duration_s: Annotated[float | None, Field(gt=0, le=86400)] = Field(
        default=None, description="stop after this much capture time, s; null: until stopped or converged")
    auto_stop: bool = Field(
        default=False, description="stop by itself once two consecutive periodic bundle solves (every 20 s of "
                                   "watched time after the first at 60 s) solved every camera, agree within "
                                   "3 cm / 0.3° and the latter's σ is under 3 cm / 0.3°; the result is then the "
                                   "end solve. In 180 s simulated replays (2 persons) it fired in 5 of 7 at 121-162 s; "
                                   "live, each solve pauses the run for tens of seconds, which count toward "
                                   "duration_s (give e.g. 300 s)")
    reference_camera: SensorId | None = Field(
        default=None, description="camera kept fixed (the gauge); default: at the first cycle, the camera in most "
                    "person hypotheses")
    initial_extrinsics: dict[str, Extrinsics] | None = Field(
        default=None, description="initial guess per camera; default the active calibration (else the guesses). A "
                    "registered camera with intrinsics but no pose yet takes part only with a pose given here")
    seed: Annotated[int, Field(ge=0)] = 0


class CameraCalibrationState(_Body):
    """One camera's current estimate in a run."""

    sensor_id: SensorId
    extrinsics: Extrinsics
    sigma_position_m: float = Field(description="σ of the largest position axis, m")
    sigma_rotation_deg: float = Field(description="σ of the largest rotation axis, degrees")
    observations: int = Field(description="keypoint observations in optimised graphs, all cycles")
    solve_observations: int | None = Field(
        default=None, description="keypoint observations in the latest joint solve (the run's bundle adjustment, "
                                  "which decides `constrained` once it has run; a camera resection moved after it "
                                  "is not constrained until a solve takes it there); none before the first")
    resections: int = Field(default=0, description="times the run placed this camera by resection: its guess was too "
                                                   "far off for its detections to join any person hypothesis")
    image_coverage: float | None = Field(
        default=None, ge=0, le=1, description="share of the camera's image where the keypoints of the run's person "
                                              "hypotheses fell (cells of a grid, each counted once it holds 1 % of "
                                              "them); null before any")
    constrained: bool
    reason: str | None = Field(default=None, description="why the camera is not constrained")
    advice: str | None = Field(
        default=None, description="what would make this camera's calibration hold better, e.g. when people were "
                                  "seen over too little of its view (the poses fit where people stood)")


class CalibrationRunState(_Body):
    """State and progress of a calibration run (GET, and each message of the progress WebSocket)."""

    run_id: int
    status: Literal["running", "converged", "finished", "stopped", "failed", "applied"]
    reference_camera: str
    elapsed_s: float = Field(description="capture time covered so far, s")
    framesets_seen: int
    framesets_used: int
    hypotheses_total: int = Field(description="person hypotheses made")
    hypotheses_queued: int
    hypotheses_used: int = Field(description="hypotheses in optimised graphs, summed over cycles")
    cycles: int
    cycle_s: float | None = Field(default=None, description="mean wall time of a cycle, s")
    reprojection_px: float | None = Field(default=None, description="mean keypoint reprojection error, last cycle")
    solving_s: float | None = Field(
        default=None, description="seconds the run's calibration process has spent so far on its current step, once "
                                  "that is over 2 s: a bundle adjustment over the run's archive (a periodic one "
                                  "with auto_stop, a camera's resection, or the final one after a stop or at the "
                                  "end of duration_s), during which elapsed_s and cycles stand still; null while "
                                  "it takes framesets cycle by cycle")
    converged: bool
    converged_after_s: float | None = None
    cameras: list[CameraCalibrationState]
    unconstrained: dict[str, str] = Field(default_factory=dict, description="camera → reason")
    applied_version: int | None = None
    error: str | None = None


class ConsoleSession(_Body):
    """What the web console learns once its admin token is accepted (GET /console/session)."""

    viewer_url: str | None = Field(default=None, description="the 3D view, when the backend serves one")
