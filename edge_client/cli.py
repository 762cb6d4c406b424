"""`smartedge sensor …`: the command line of one edge sensor process.

Also runnable without the console script: `python -m edge_client.cli --server … --id … …`.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError

from api.camera_file import CameraFileError, load_camera_file
from api.messages import Encoding, SensorKind
from edge_client.daemon import Sensor
from edge_client.settings import Settings
from edge_client.sources.sim import default_world_epoch_s
from edge_client.sources.spec import SourceOptions, SourceSpecError, parse_source

log = logging.getLogger("edge_client")

_EPILOG = """\
sources:
  sim:<scene>[?persons=6&seed=1&cameras=N&camera=ID]
        one camera of the simulated world (scene: room or lab); the camera defaults to --sim-camera,
        else the sensor id (room cameras are cam_0, cam_1, …)
  replay:<path>[?loop=1&realtime=1]
        a percept recording written by --record (capture times shifted to now)
  shelf:<dir>:<cam>
        a camera of the Shelf benchmark (bottom-up detections, fused with feedback)
  video:<file|folder|device index|rtsp://…>
        images through OpenCV, person detector + keypoint net on the sensor (images stay here)

environment: every setting also reads SMARTEDGE_SENSOR_<NAME> (e.g. SMARTEDGE_SENSOR_TOKEN keeps the
token out of the process list). The sensor never sends images, only percepts.

example:
  smartedge sensor --server http://127.0.0.1:8000 --id cam_0 --token $TOKEN --source sim:room?persons=4
"""


def add_sensor_arguments(parser: argparse.ArgumentParser) -> None:
    """The sensor's flags, for `smartedge sensor` and `python -m edge_client.cli`."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _EPILOG
    g = parser.add_argument_group("connection")
    g.add_argument("--server", metavar="URL",
                   help="backend URL, http(s):// or ws(s):// (default http://127.0.0.1:8000)")
    g.add_argument("--id", dest="sensor_id", metavar="ID",
                   help="this sensor's id as registered at the backend (or SMARTEDGE_SENSOR_SENSOR_ID)")
    g.add_argument("--token", metavar="T", help="this sensor's token (or SMARTEDGE_SENSOR_TOKEN)")
    g.add_argument("--encoding", choices=[e.value for e in Encoding],
                   help="socket encoding asked for at hello (default msgpack; json is readable)")
    g.add_argument("--kind", choices=[k.value for k in SensorKind], help="static (default), mobile or robot")
    s = parser.add_argument_group("source")
    s.add_argument("--source", metavar="SRC", required=True, help="where observations come from (see below)")
    s.add_argument("--camera", metavar="CAMERA_FILE",
                   help="intrinsics (+ optional T_world_camera) announced at hello: our JSON/YAML layout or "
                        "OpenCV calibration YAML; default: the source's own camera")
    s.add_argument("--rate", type=float, default=30.0, metavar="HZ", help="simulated frame rate (default 30)")
    s.add_argument("--sim-epoch", type=float, metavar="S",
                   help="absolute time (s since 1970) at which the simulated world starts; all sensors of "
                        "one world must share it (default: the start of the current UTC hour)")
    s.add_argument("--sim-camera", metavar="ID", help="which simulated camera (default: the sensor id)")
    s.add_argument("--t0", type=float, metavar="S",
                   help="replay/shelf: absolute capture time of the first frame; give every replaying "
                        "sensor the same so their frames line up (default: now)")
    p = parser.add_argument_group("run")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N perceived frames")
    p.add_argument("--record", metavar="PATH", help="write the outgoing percepts as a recording (JSON lines)")
    p.add_argument("--feedback-log", metavar="PATH",
                   help="write every received feedback with its arrival time (JSON lines, benchmarks)")
    p.add_argument("--no-feedback", action="store_true", help="perception ignores feedback")
    p.add_argument("--feedback-max-age", type=float, metavar="S",
                   help="feedback further than S from a frame's capture time is ignored (default 0.5)")
    p.add_argument("--buffer", type=int, metavar="N",
                   help="percepts kept while the backend is away (default 300, oldest dropped)")
    p.add_argument("--catch-up", type=float, metavar="S", dest="catch_up_s",
                   help="after a stall, frames up to S late are still perceived when perception has room "
                        "(default 0.2; 0: the newest frame due always wins)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, overridden by the flags that were given."""
    given: dict[str, Any] = {
        "server_url": args.server, "sensor_id": args.sensor_id, "token": args.token,
        "encoding": args.encoding, "kind": args.kind, "feedback_max_age_s": args.feedback_max_age,
        "buffer_max_percepts": args.buffer, "catch_up_s": args.catch_up_s,
    }
    return Settings(**{k: v for k, v in given.items() if v is not None})


def run_from_args(args: argparse.Namespace) -> int:
    """Run one sensor until its source ends, --duration/--max-frames, SIGINT or SIGTERM. Exit code."""
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = settings_from_args(args)
    except ValidationError as e:
        first = e.errors()[0]
        name = ".".join(map(str, first["loc"]))
        flag = {"sensor_id": "--id", "server_url": "--server", "catch_up_s": "--catch-up"}.get(name, name)
        print(f"error: {flag} (or SMARTEDGE_SENSOR_{name.upper()}): {first['msg']}", file=sys.stderr)
        return 2
    try:
        camera = load_camera_file(args.camera) if args.camera else None
        options = SourceOptions(
            camera_id=args.sim_camera or settings.sensor_id, rate_hz=args.rate,
            world_epoch_s=args.sim_epoch if args.sim_epoch is not None else default_world_epoch_s(),
            feedback_max_age_s=settings.feedback_max_age_s, feedback_enabled=not args.no_feedback,
            start_time_s=args.t0, camera_file=args.camera,
        )
        source, perception = parse_source(args.source, options)
    except (CameraFileError, SourceSpecError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if camera is not None and camera[0] != source.intrinsics:
        log.warning("--camera %s differs from the source's own intrinsics; announcing the file's",
                    args.camera)
    sensor = Sensor(settings, source, perception, camera=camera, record_path=args.record,
                    feedback_log_path=args.feedback_log, duration_s=args.duration, max_frames=args.max_frames)
    summary = asyncio.run(_run(sensor))
    print(summary.to_json(), flush=True)
    return 0


async def _run(sensor: Sensor) -> Any:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, sensor.request_stop, f"signal {signal.Signals(sig).name}")
    try:
        return await sensor.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m edge_client.cli",
        description="Run one smart edge sensor. It never sends images: only percepts.")
    add_sensor_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
