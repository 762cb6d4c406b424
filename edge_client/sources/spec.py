"""Source strings (`--source`) → a (Source, Perception) pair.

    sim:<scene>[?persons=6&seed=1&cameras=N&camera=ID&depth=1]   a camera of the simulated world
                                                        (depth=1: also an RGB-D camera sending
                                                        semantic clouds; scene lab-furnished)
    replay:<path>[?loop=1&realtime=1]                   a percept recording (edge_client/recording.py)
    shelf:<dir>:<cam>[?start=300&end=600]               a Shelf benchmark camera (bottom-up detections)
    video:<file|folder|device index|rtsp://…>           images through OpenCV → on-sensor pose nets
    rgbd:<folder>                                       colour + aligned depth (edge_client/sources/rgbd.py)

The modules behind each scheme are imported only when used (the simulator and the perception
stages are heavy, and a replaying sensor needs neither).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl

from edge_client.sources.base import Perception, Source

SCHEMES = ("sim", "replay", "shelf", "video", "rgbd")
_SIM_KEYS = {"persons": int, "seed": int, "cameras": int, "camera": str, "depth": bool}
_REPLAY_KEYS = {"loop": bool, "realtime": bool}
_SHELF_KEYS = {"start": int, "end": int}
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off"}


class SourceSpecError(ValueError):
    """A --source string that cannot be used; the message says what is wrong and the right form."""


@dataclass(frozen=True)
class SourceOptions:
    """What the daemon's settings decide about a source, beyond its spec string.

    camera_id: which simulated camera (a spec's `camera=` wins; default: the sensor id).
    rate_hz: simulated frame rate. world_epoch_s: shared sim epoch (None = start of this UTC hour).
    feedback_max_age_s / feedback_enabled: how the perception stage uses feedback.
    start_time_s: replay/shelf: absolute capture time of the first frame (None = when it starts);
        sensors replaying one take together share it so their frames line up.
    camera_file: video: the lens of the images (else VideoSource guesses one).
    """

    camera_id: str | None = None
    rate_hz: float = 30.0
    world_epoch_s: float | None = None
    feedback_max_age_s: float = 0.5
    feedback_enabled: bool = True
    start_time_s: float | None = None
    camera_file: str | None = None


def parse_source(spec: str, options: SourceOptions | None = None) -> tuple[Source, Perception]:
    """Build the source and its matching perception for a --source string."""
    opts = options or SourceOptions()
    scheme, sep, rest = spec.partition(":")
    if not sep or scheme not in SCHEMES:
        raise SourceSpecError(
            f"--source {spec!r}: unknown source; use one of "
            "sim:<scene>[?persons=6&seed=1&cameras=N&camera=ID], replay:<path>, shelf:<dir>:<cam>, "
            "video:<file|folder|device|url>, rgbd:<folder>")
    builders: dict[str, Callable[[str, str, SourceOptions], tuple[Source, Perception]]] = {
        "sim": _sim, "replay": _replay, "shelf": _shelf, "video": _video, "rgbd": _rgbd,
    }
    return builders[scheme](spec, rest, opts)


def _query(spec: str, text: str, keys: dict[str, type]) -> dict[str, object]:
    out: dict[str, object] = {}
    try:
        pairs = parse_qsl(text, keep_blank_values=True, strict_parsing=True)
    except ValueError:
        raise SourceSpecError(f"--source {spec!r}: options must look like key=value&key=value") from None
    for key, value in pairs:
        kind = keys.get(key)
        if kind is None:
            raise SourceSpecError(f"--source {spec!r}: unknown option {key!r}; allowed: {', '.join(keys)}")
        if kind is int:
            try:
                number = int(value)
            except ValueError:
                raise SourceSpecError(f"--source {spec!r}: {key} must be an integer, got {value!r}") from None
            if number < 0 or (key == "cameras" and number == 0):
                lowest = "positive" if key == "cameras" else "≥ 0"
                raise SourceSpecError(f"--source {spec!r}: {key} must be {lowest}, got {number}")
            out[key] = number
        elif kind is bool:
            if value.lower() not in _TRUE | _FALSE:
                raise SourceSpecError(f"--source {spec!r}: {key} must be 0 or 1, got {value!r}")
            out[key] = value.lower() in _TRUE
        else:
            if not value:
                raise SourceSpecError(f"--source {spec!r}: {key} must not be empty")
            out[key] = value
    return out


def _sim(spec: str, rest: str, opts: SourceOptions) -> tuple[Source, Perception]:
    scene, _, query = rest.partition("?")
    if not scene:
        raise SourceSpecError(f"--source {spec!r}: name the scene, e.g. sim:room or sim:lab")
    q = _query(spec, query, _SIM_KEYS)
    camera_id = q.get("camera", opts.camera_id)
    if camera_id is None:
        raise SourceSpecError(f"--source {spec!r}: which camera? add camera=<id> or pass --sim-camera")
    from edge_client.perception.feedback_fusion import FeedbackSettings  # noqa: PLC0415
    from edge_client.perception.topdown import TopDownPerception, TopDownSettings  # noqa: PLC0415
    from edge_client.sources.sim import SimSource  # noqa: PLC0415

    try:
        source = SimSource(scene, str(camera_id), n_persons=int(q.get("persons", 6)),  # type: ignore[call-overload]
                           seed=int(q.get("seed", 1)), rate_hz=opts.rate_hz,  # type: ignore[call-overload]
                           world_epoch_s=opts.world_epoch_s,
                           n_cameras=q.get("cameras"),  # type: ignore[arg-type]
                           depth=bool(q.get("depth", False)))
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise SourceSpecError(f"--source {spec!r}: {e}") from None
    fb = FeedbackSettings(max_age_s=opts.feedback_max_age_s, enabled=opts.feedback_enabled)
    return source, TopDownPerception(TopDownSettings(feedback=fb))


def _replay(spec: str, rest: str, opts: SourceOptions) -> tuple[Source, Perception]:
    path, query = rest, ""
    if "?" in rest and "=" in rest.rpartition("?")[2]:
        path, _, query = rest.rpartition("?")
    if not path:
        raise SourceSpecError(f"--source {spec!r}: give the recording, e.g. replay:run.jsonl")
    q = _query(spec, query, _REPLAY_KEYS)
    from edge_client.recording import RecordingError  # noqa: PLC0415
    from edge_client.sources.replay import RecordedPerception, ReplaySource  # noqa: PLC0415

    if not Path(path).is_file():
        raise SourceSpecError(f"--source {spec!r}: recording {path!r} not found")
    try:
        source = ReplaySource(path, realtime=bool(q.get("realtime", True)), loop=bool(q.get("loop", False)),
                              t0=opts.start_time_s)
    except RecordingError as e:
        raise SourceSpecError(f"--source {spec!r}: {e}") from None
    return source, RecordedPerception()


def _shelf(spec: str, rest: str, opts: SourceOptions) -> tuple[Source, Perception]:
    query = ""
    if "?" in rest and "=" in rest.rpartition("?")[2]:
        rest, _, query = rest.rpartition("?")
    frames = _query(spec, query, _SHELF_KEYS)  # start/end: the Shelf frame range (inclusive)
    folder, sep, camera = rest.rpartition(":")
    if not sep or not folder or not camera:
        raise SourceSpecError(f"--source {spec!r}: use shelf:<dir>:<cam>, e.g. shelf:../shared/data/shelf:0")
    if not Path(folder).is_dir():
        raise SourceSpecError(f"--source {spec!r}: Shelf folder {folder!r} not found")
    from edge_client.perception.bottomup import BottomUpPerception  # noqa: PLC0415
    from edge_client.perception.feedback_fusion import FeedbackSettings  # noqa: PLC0415
    from edge_client.sources.shelf import from_spec  # noqa: PLC0415

    try:
        source = from_spec(f"shelf:{rest}", t0=opts.start_time_s,
                           **{("start_frame" if k == "start" else "end_frame"): v for k, v in frames.items()})
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise SourceSpecError(f"--source {spec!r}: {e}") from None
    fb = FeedbackSettings(max_age_s=opts.feedback_max_age_s, enabled=opts.feedback_enabled)
    return source, BottomUpPerception(fb)


def _video(spec: str, rest: str, opts: SourceOptions) -> tuple[Source, Perception]:
    if not rest:
        raise SourceSpecError(f"--source {spec!r}: give a video file, image folder, device index or URL")
    if not (rest.isdigit() or "://" in rest or Path(rest).exists()):
        raise SourceSpecError(f"--source {spec!r}: {rest!r} not found")
    from edge_client.perception.feedback_fusion import FeedbackSettings  # noqa: PLC0415
    from edge_client.perception.image_pipeline import ImagePerception, ImagePipelineSettings  # noqa: PLC0415
    from edge_client.sources.video import VideoSource  # noqa: PLC0415

    try:
        source = VideoSource(rest, camera_file=opts.camera_file)
    except ValueError as e:
        raise SourceSpecError(f"--source {spec!r}: {e}") from None
    fb = FeedbackSettings(max_age_s=opts.feedback_max_age_s, enabled=opts.feedback_enabled)
    return source, ImagePerception(ImagePipelineSettings(feedback=fb))


def _rgbd(spec: str, rest: str, opts: SourceOptions) -> tuple[Source, Perception]:
    if not rest or not Path(rest).is_dir():
        raise SourceSpecError(f"--source {spec!r}: give an RGB-D recording folder (color/, depth/)")
    from edge_client.perception.feedback_fusion import FeedbackSettings  # noqa: PLC0415
    from edge_client.perception.image_pipeline import ImagePerception, ImagePipelineSettings  # noqa: PLC0415
    from edge_client.sources.rgbd import RGBDSource  # noqa: PLC0415

    try:
        source = RGBDSource(rest, camera_file=opts.camera_file, rate_hz=opts.rate_hz)
    except ValueError as e:
        raise SourceSpecError(f"--source {spec!r}: {e}") from None
    fb = FeedbackSettings(max_age_s=opts.feedback_max_age_s, enabled=opts.feedback_enabled)
    return source, ImagePerception(ImagePipelineSettings(feedback=fb))
